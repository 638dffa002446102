"""`yonosplat make-data`: render procedural Blender scenes into training datasets.

The rendering runs in a child process, ``python -m yonosplat_datagen`` in this same Python:
the generator is the separate package yonosplat-datagen (datagen/ in a checkout), which
imports bpy; this process never imports bpy. It reads the child's progress lines, and
packs each finished scene into the requested formats:

    OUT/re10k/{train,test}/NNNNNN.torch + index.json    (RE10K chunks, with `depths`)
    OUT/nerfstudio/{train,test}/<scene>/transforms.json + images/ + depth/

Every frame carries its Cycles depth pass (z along the camera axis, scene units) for the
point-map loss (`yonosplat train --depth-weight`); Blender before 5.0 writes no depth.

Scene i depends only on (--seed, i). Test scenes are spread evenly through the indices
(--test-fraction 0.1: scenes 9, 19, 29, ...). A second run into the same OUT skips scenes that are already there, so an
interrupted run resumes, and a larger --scenes extends a dataset. Ctrl-C stops the
child; every file is written atomically and chunks that were not finished are not
written, so OUT stays consistent. The packing itself is yonosplat.data.packing.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from ..errors import InputError  # a ValueError: the CLI prints it without a traceback
from ..io.atomic import atomic_write

DATASET_FORMATS = ("re10k", "nerfstudio")
STAGING = ".renders"


def scene_key(seed: int, index: int) -> str:
    """Must match yonosplat_datagen.generate.scene_key (the child checks nothing; we check it)."""
    return f"synth_s{seed}_{index:05d}"


def split_for(index: int, test_fraction: float) -> str:
    """Spread test scenes evenly (fraction 0.1: scenes 9, 19, 29, ...), independent of
    --scenes, so that extending a dataset never moves a scene from one split to the other."""
    return "test" if int((index + 1) * test_fraction) > int(index * test_fraction) else "train"


def check_blender_engine() -> None:
    """The child is this Python, so what it will import must be findable here."""
    missing = [name for name in ("yonosplat_datagen", "bpy") if importlib.util.find_spec(name) is None]
    if missing:
        raise InputError(f"{' and '.join(missing)} {'is' if len(missing) == 1 else 'are'} not importable in "
                         f"{sys.executable}; make-data --engine blender renders with the yonosplat-datagen package "
                         "and Blender's Python module bpy in this Python: pip install ./datagen from a checkout of "
                         "the project, and pip install bpy==5.0.1 (Python 3.11). --engine raycast needs neither")


def register(subparsers) -> None:
    p = subparsers.add_parser("make-data", help="render synthetic training scenes with Blender (bpy)",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="dataset folder (created; existing scenes are kept and skipped)")
    p.add_argument("--scenes", type=int, required=True, help="number of scenes")
    p.add_argument("--frames", type=int, default=24, help="frames per scene (default 24)")
    p.add_argument("--size", type=int, nargs="+", default=[224], metavar="PX",
                   help="image size in pixels: one number (square) or WIDTH HEIGHT (default 224)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--format", choices=["re10k", "nerfstudio", "both"], default="both")
    p.add_argument("--samples", type=int, default=4, help="Cycles samples per pixel (denoised; default 4)")
    p.add_argument("--no-denoise", action="store_true", help="turn the OpenImageDenoise denoiser off")
    p.add_argument("--device", choices=["auto", "cpu"], default="auto", help="auto: Cycles on a GPU when one is found")
    p.add_argument("--test-fraction", type=float, default=0.1, help="share of scenes in the test split")
    p.add_argument("--chunk-size", type=int, default=8, help="scenes per RE10K chunk file (default 8)")
    p.add_argument("--image-format", choices=["png", "jpeg"], default="png", help="image encoding in RE10K chunks")
    p.add_argument("--engine", choices=["blender", "raycast"], default="blender",
                   help="blender: Cycles scenes (rich, seconds per frame); raycast: the fast procedural ray caster of "
                        "yonosplat.data.procedural (textured rooms with boxes and spheres, milliseconds per frame; "
                        "RE10K chunks only)")
    p.add_argument("--workers", type=int, default=1,
                   help="--engine raycast: processes rendering scenes at once (default 1); the scenes are the same")
    p.set_defaults(func=run)


def _validate(args) -> tuple[int, int]:
    problems = []
    if args.scenes < 1:
        problems.append(f"--scenes must be at least 1 (got {args.scenes})")
    if args.frames < 2:
        problems.append(f"--frames must be at least 2 (got {args.frames}): training needs two views per scene")
    if len(args.size) not in (1, 2) or min(args.size) < 8 or max(args.size) > 4096:
        problems.append(f"--size takes one or two numbers between 8 and 4096 (got {args.size})")
    if args.samples < 1:
        problems.append(f"--samples must be at least 1 (got {args.samples})")
    if not 0.0 <= args.test_fraction <= 1.0:
        problems.append(f"--test-fraction must be between 0 and 1 (got {args.test_fraction})")
    if args.chunk_size < 1:
        problems.append(f"--chunk-size must be at least 1 (got {args.chunk_size})")
    if args.workers < 1:
        problems.append(f"--workers must be at least 1 (got {args.workers})")
    elif args.workers > 1 and args.engine != "raycast":
        problems.append("--workers applies to --engine raycast only (Blender renders one scene at a time)")
    if problems:
        raise InputError("; ".join(problems))
    return (args.size[0], args.size[0]) if len(args.size) == 1 else (args.size[0], args.size[1])


def run(args) -> int:
    from ..data.packing import ScenePacker
    from ..io.output_set import check_writable

    width, height = _validate(args)
    check_writable(args.out)  # this command adds to --out (existing scenes are kept), so no output set
    if args.engine == "raycast":
        return _run_raycast(args, width, height)
    check_blender_engine()
    formats = DATASET_FORMATS if args.format == "both" else (args.format,)
    out = Path(args.out)
    _check_same_settings(out, args, width, height)
    out.mkdir(parents=True, exist_ok=True)
    split_of = {i: split_for(i, args.test_fraction) for i in range(args.scenes)}
    packer = ScenePacker(out, formats, args.chunk_size, args.image_format)
    todo = [i for i in range(args.scenes) if not packer.has(scene_key(args.seed, i), split_of[i])]
    if not todo:
        print(f"make-data: all {args.scenes} scenes are already in {out}", file=sys.stderr)
        return 0
    staging = out / STAGING
    staging.mkdir(exist_ok=True)
    command = [sys.executable, "-m", "yonosplat_datagen", "--out", str(staging), "--seed", str(args.seed),
               "--indices", ",".join(map(str, todo)), "--frames", str(args.frames),
               "--size", str(width), str(height), "--samples", str(args.samples), "--device", args.device]
    if args.no_denoise:
        command.append("--no-denoise")
    log_path = staging / "blender.log"
    started = time.perf_counter()
    try:
        device = _render_in_blender(command, log_path, len(todo), args.frames, args.seed, split_of, packer)
    except BaseException:
        packer.flush()  # scenes rendered before an interruption or failure are kept
        packer.remove_partial()
        if not isinstance(sys.exc_info()[1], InputError):  # keep the log for a failed render
            shutil.rmtree(staging, ignore_errors=True)
        raise
    packer.flush()
    seconds = time.perf_counter() - started
    _write_summary(out, args, width, height, formats, len(todo), seconds, device)
    shutil.rmtree(staging, ignore_errors=True)
    print(f"make-data: {len(todo)} scenes ({len(todo) * args.frames} frames) in {seconds:.0f} s "
          f"({seconds / (len(todo) * args.frames):.2f} s per frame, {device}) -> {out}", file=sys.stderr)
    return 0


def _render_in_blender(command, log_path, n_scenes, frames, seed, split_of, packer) -> str:
    """Run the child, show progress, pack scenes as they finish; returns the render device."""
    from tqdm import tqdm

    device = "unknown"
    with open(log_path, "w") as log, tqdm(total=n_scenes * frames, unit="frame", desc="rendering") as bar:
        child = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=log, text=True)
        try:
            done = 0
            for line in child.stdout:
                try:
                    event = json.loads(line)
                except json.JSONDecodeError:
                    continue  # not one of ours
                kind = event.get("event")
                if kind == "start":
                    device = event.get("device", device)
                elif kind == "frame":
                    bar.update(1)
                elif kind == "scene":
                    folder = Path(event["folder"])
                    if folder.name != scene_key(seed, event["scene"]):
                        raise InputError(f"the generator wrote {folder.name}, expected {scene_key(seed, event['scene'])}; "
                                        "the yonosplat-datagen package and the backend disagree on scene names "
                                        "(install matching versions of both)")
                    packer.add(folder, split_of[event["scene"]])
                    shutil.rmtree(folder, ignore_errors=True)
                    done += 1
                    bar.set_postfix(scenes=f"{done}/{n_scenes}")
                elif kind == "error":
                    raise InputError(event.get("message", "the scene generator failed"))
            code = child.wait()
        except BaseException:
            _stop(child)
            raise
    if code != 0:
        tail = "".join(Path(log_path).read_text(errors="replace").splitlines(keepends=True)[-15:])
        raise InputError(f"the scene generator exited with code {code}; the end of {log_path}:\n{tail}")
    return device


def _stop(child: subprocess.Popen) -> None:
    """End the child we started (it may already have had the terminal's Ctrl-C)."""
    if child.poll() is None:
        child.terminate()
        try:
            child.wait(timeout=10)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def _check_same_settings(out: Path, args, width: int, height: int) -> None:
    """Extending or resuming a dataset must not mix frame counts, sizes or seeds' meanings."""
    summary_path = out / "make_data.json"
    if not summary_path.is_file():
        return
    try:
        before = json.loads(summary_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        return  # an unreadable summary is rewritten at the end of this run
    mismatched = [f"--{name} {before.get(key)} (now {now})" for name, key, now in
                  (("frames", "frames", args.frames), ("size", "size", [width, height]),
                   ("test-fraction", "test_fraction", args.test_fraction))
                  if key in before and before[key] != now]
    if mismatched:
        raise InputError(f"{out} was made with {', '.join(mismatched)}; use the same settings to extend it, "
                         "or choose a new --out")


def _write_summary(out: Path, args, width, height, formats, rendered, seconds, device) -> None:
    """OUT/make_data.json: how the data was made, for model cards and for reproducing it."""
    summary = {
        "command": "yonosplat make-data",
        "scenes": args.scenes, "frames": args.frames, "size": [width, height], "seed": args.seed,
        "formats": list(formats), "samples": args.samples, "denoise": not args.no_denoise,
        "test_fraction": args.test_fraction, "device": device,
        "last_run": {"rendered_scenes": rendered, "seconds": round(seconds, 1),
                     "seconds_per_frame": round(seconds / max(1, rendered * args.frames), 3)},
    }
    with atomic_write(out / "make_data.json", "w") as handle:
        json.dump(summary, handle, indent=1)


def _run_raycast(args, width: int, height: int) -> int:
    """The procedural ray caster: no bpy, RE10K chunks under OUT/re10k/{train,test}."""
    from tqdm import tqdm

    from ..data.procedural import write_procedural_dataset

    if args.format == "nerfstudio":
        raise InputError("--engine raycast writes RE10K chunks only; use --format re10k")
    out = Path(args.out) / "re10k"
    started = time.perf_counter()
    with tqdm(total=args.scenes, desc="scenes", unit="scene", file=sys.stderr) as bar:
        counts = write_procedural_dataset(out, args.scenes, args.frames, (width, height), args.seed,
                                          args.test_fraction, args.chunk_size,
                                          progress=lambda stage, fraction: bar.update(1), workers=args.workers)
    seconds = time.perf_counter() - started
    print(f"make-data: {args.scenes} ray-cast scenes ({counts}) in {seconds:.0f} s -> {out}", file=sys.stderr)
    return 0
