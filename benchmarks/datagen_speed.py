"""Seconds per rendered frame of the synthetic data engine (yonosplat_addon/datagen).

    .venv/bin/python benchmarks/datagen_speed.py [--scenes 4] [--frames 8] [--size 224] [--samples 4 8]

Renders the same scenes (seed 0) once per sample count with the denoiser on, plus once
with it off at the first sample count, in the generator's child process, exactly as
`yonosplat make-data` runs it. Writes benchmarks/results/datagen_speed.json with the
per-frame render time (camera moves only: the scene is built once), the per-scene
set-up time, the machine's core count and its load average (the 2-core CI machine is
shared, so a loaded machine gives slower figures), and a contact sheet of the first
setting's frames to benchmarks/results/datagen_preview.jpg.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "datagen_speed.json"
PREVIEW = REPO / "benchmarks" / "results" / "datagen_preview.jpg"


def save_preview(out: Path, scenes: int, frames: int, path: Path) -> None:
    """A contact sheet: one row per scene, its first, middle and last frame."""
    import numpy as np
    from PIL import Image

    rows = []
    for i in range(scenes):
        folder = out / f"synth_s0_{i:05d}"
        picks = sorted({0, frames // 2, frames - 1})
        rows.append(np.concatenate([np.array(Image.open(folder / f"frame_{f:04d}.png")) for f in picks], axis=1))
    tmp = path.with_suffix(".tmp.jpg")
    Image.fromarray(np.concatenate(rows, axis=0)).save(tmp, quality=88)
    os.replace(tmp, path)


def run(scenes, frames, size, samples, denoise, out, preview=None):
    command = [sys.executable, "-m", "yonosplat_datagen", "--out", str(out), "--seed", "0", "--first", "0",
               "--count", str(scenes), "--frames", str(frames), "--size", str(size), "--samples", str(samples),
               "--device", "auto"]
    if not denoise:
        command.append("--no-denoise")
    load_before = os.getloadavg()[0]
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True)
    wall = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - usage.ru_utime) + (after.ru_stime - usage.ru_stime)
    if done.returncode != 0:
        raise SystemExit(f"generator failed:\n{done.stderr[-3000:]}")
    events = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    device = next(e["device"] for e in events if e["event"] == "start")
    metas = [json.loads((out / f"synth_s0_{i:05d}" / "cameras.json").read_text()) for i in range(scenes)]
    render = sum(m["render"]["render_seconds"] for m in metas)
    build = sum(m["render"]["build_seconds"] for m in metas)
    kinds = [f"{m['kind']}/{m['path']}" for m in metas]
    if preview:
        save_preview(out, scenes, frames, preview)
    shutil.rmtree(out)
    return {
        "samples": samples, "denoise": denoise, "device": device, "scenes": scenes, "frames_per_scene": frames,
        "size": size, "kinds": kinds,
        "seconds_per_frame_render": round(render / (scenes * frames), 3),
        "seconds_per_scene_build": round(build / scenes, 3),
        "seconds_per_frame_wall": round(wall / (scenes * frames), 3),
        # CPU time barely depends on what else runs: divided by the cores it estimates
        # the wall time on an idle machine (bpy start-up included).
        "cpu_seconds_per_frame": round(cpu / (scenes * frames), 3),
        "idle_estimate_seconds_per_frame": round(cpu / (scenes * frames) / os.cpu_count(), 3),
        "wall_seconds_including_bpy_start": round(wall, 1),
        "load_average_before": round(load_before, 2), "load_average_after": round(os.getloadavg()[0], 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--samples", type=int, nargs="+", default=[4, 8])
    parser.add_argument("--output", default=str(RESULTS))
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        settings = [(s, True) for s in args.samples] + [(args.samples[0], False)]
        for n, (samples, denoise) in enumerate(settings):
            row = run(args.scenes, args.frames, args.size, samples, denoise, Path(tmp) / f"s{samples}{denoise}",
                      preview=PREVIEW if n == 0 else None)
            print(json.dumps(row), flush=True)
            rows.append(row)
    result = {
        "benchmark": "datagen_speed", "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "machine": {"cpu_cores": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                    "python": platform.python_version()},
        "note": ("render = Cycles wall time per frame with the scene already built; wall includes bpy "
                 "start-up; idle estimate = child CPU seconds per frame / cores"),
        "rows": rows,
    }
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    tmp_path = Path(args.output).with_suffix(".json.tmp")
    tmp_path.write_text(json.dumps(result, indent=1))
    os.replace(tmp_path, args.output)  # atomic, like every file the project writes
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
