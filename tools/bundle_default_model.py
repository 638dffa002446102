"""Copy a training run's weights into the package as the default model, with provenance.

    .venv/bin/python tools/bundle_default_model.py RUN_DIR [--image-size HxW] [--target PATH] [--fp16]

--image-size sets the input resolution the bundled config asks for (default: the
resolution the run trained at); the network itself is resolution-independent.
--target writes the pair elsewhere than the package (tools/gpu_run.py returns its model
so); --fp16 stores the tensors in float16 (half the size; loading turns them back into
float32).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from yonosplat.checkpoint import load_checkpoint, save_checkpoint

TARGET = Path(__file__).resolve().parents[1] / "backend" / "yonosplat" / "weights" / "default.safetensors"


def _describe_data(settings: dict) -> str:
    """'N training scenes of DIR at WxH' from the run's settings and the dataset's index."""
    parts = []
    for folder in settings.get("data", []):
        index = Path(folder) / "train" / "index.json"
        scenes = len(json.loads(index.read_text())) if index.is_file() else None
        parts.append(f"{scenes if scenes is not None else '?'} training scenes of {Path(folder).name}")
    size = settings.get("image_size")
    where = f" at {size[1]}x{size[0]}" if size else ""
    return "procedural ray-cast scenes with depth maps (yonosplat.data.procedural): " + ", ".join(parts) + where


RECIPE_KEYS = ("preset", "lr", "warmup", "min_views", "max_views", "targets", "min_gap", "dtype", "image_size",
               "t_start", "t_end", "gt_final", "pose_weight", "depth_weight", "geometry_only")


def _stages(run: Path) -> list[dict]:
    """The run and the runs it was initialised from (--init RUN/model.safetensors), oldest
    first: steps, seconds and recipe of each. A run initialised from a bundled model (such
    as the default model itself) inherits the stages that model records."""
    from yonosplat.checkpoint import read_config

    stages = []
    while run is not None:
        settings = json.loads((run / "settings.json").read_text()) if (run / "settings.json").is_file() else {}
        rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
        trained = [r for r in rows if "seconds" in r]
        stages.append({"run": run.name, "steps": int(trained[-1]["step"]) if trained else 0,
                       "seconds": round(sum(r["seconds"] for r in trained), 1),
                       "recipe": {k: settings[k] for k in RECIPE_KEYS if k in settings}})
        init = settings.get("init")
        run = Path(init).parent if init and (Path(init).parent / "metrics.jsonl").is_file() else None
        if init and run is None and Path(init).suffix == ".safetensors":
            stages.extend(reversed(read_config(init)[1].get("stages", [])))
    return stages[::-1]


def main(run: Path, image_size: tuple[int, int] | None, target: Path = TARGET, fp16: bool = False) -> Path:
    model, _meta = load_checkpoint(run)
    settings = json.loads((run / "settings.json").read_text()) if (run / "settings.json").is_file() else {}
    if image_size or settings.get("image_size"):  # runs before the loop recorded it kept the preset's size
        model.cfg = dataclasses.replace(model.cfg, image_size=tuple(image_size or settings["image_size"]))
    stages = _stages(run)
    step = sum(stage["steps"] for stage in stages)
    provenance = {
        "name": f"yonosplat-{model.cfg.name}-procedural (default, {step} steps)",
        "trained": True,
        "step": step,
        "data": _describe_data(settings),
        "training_seconds": round(sum(stage["seconds"] for stage in stages), 1),
        "stages": stages,
        "input_size": list(model.cfg.image_size),
        "license": "MIT (trained by the YoNoSplat-for-Blender developers; no third-party weights)",
    }
    if fp16:
        model = model.half()
        provenance["stored_as"] = "float16"
    save_checkpoint(model, target, meta=provenance)
    print(f"{target} ({target.stat().st_size / 1e6:.1f} MB): {provenance['name']}")
    return target


if __name__ == "__main__":
    from yonosplat.commands.train import _height_width  # the parser of `yonosplat train --image-size`

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--image-size", type=_height_width, default=None, metavar="HxW")
    parser.add_argument("--target", type=Path, default=TARGET, help="NAME.safetensors to write (default: the package's)")
    parser.add_argument("--fp16", action="store_true", help="store the tensors in float16")
    args = parser.parse_args()
    main(args.run, args.image_size, args.target, args.fp16)
