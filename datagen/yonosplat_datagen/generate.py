"""Render procedural scenes to plain folders: PNG frames, z-depth maps (.npy) and ``cameras.json``.

Run with a Python that has bpy (the project's .venv, or Blender itself)::

    python -m yonosplat_datagen --out STAGING --seed 0 --first 0 --count 10 --frames 24 --size 224
    python -m yonosplat_datagen --out STAGING --seed 0 --indices 3,7 ...
    blender --background --python datagen/yonosplat_datagen/__main__.py -- --out STAGING ...

``yonosplat make-data`` runs this as a child process and packs the folders into RE10K
chunks and nerfstudio scenes. Each scene ``i`` depends only on (seed, i), so scenes can
be rendered in any order or in several processes and still come out the same.

Progress goes to stdout as one JSON object per line (``{"event": ...}``); Blender's own
chatter is moved to stderr so it cannot interleave with those lines.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time

import numpy as np

CAMERAS_FILE = "cameras.json"


def scene_key(seed: int, index: int) -> str:
    return f"synth_s{seed}_{index:05d}"


def scene_rng(seed: int, index: int) -> np.random.Generator:
    """Independent random stream per scene, fixed by (seed, index) alone."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


class Reporter:
    """Writes protocol lines to the original stdout; everything else printed goes to stderr."""

    def __init__(self) -> None:
        sys.stdout.flush()
        self._out = os.fdopen(os.dup(1), "w", buffering=1)
        os.dup2(2, 1)  # C-level prints from Blender (render stats) now land on stderr
        sys.stdout = sys.stderr

    def send(self, event: str, **fields) -> None:
        self._out.write(json.dumps({"event": event, **fields}) + "\n")
        self._out.flush()


def render_scene(out_root: str, seed: int, index: int, frames: int, width: int, height: int,
                 samples: int, denoise: bool, device: str, report=None) -> str:
    """Build scene ``index`` and render its frames into ``out_root/<key>``; returns that folder.

    Frames go to ``<key>.partial`` first, renamed when the last frame and cameras.json
    are written, so a folder without the suffix is always complete.
    """
    from . import render as cycles_render
    from .scene import build_random_scene

    key = scene_key(seed, index)
    final = os.path.join(out_root, key)
    partial = final + ".partial"
    shutil.rmtree(partial, ignore_errors=True)
    os.makedirs(partial)
    rng = scene_rng(seed, index)
    started = time.perf_counter()
    spec = build_random_scene(rng, frames, width, height)
    if device != "CPU":
        cycles_render.enable_gpu()  # clearing the scene reset the preferences that held the device
    cycles_render.configure_cycles(width, height, samples, denoise, device, seed=int(rng.integers(0, 2**31 - 1)))
    cam = cycles_render.add_render_camera(spec.K, width, height)
    with_depth = cycles_render.enable_depth_output(partial)
    built = time.perf_counter()
    names, depth_names = [], []
    for f in range(frames):
        cycles_render.set_camera_pose(cam, spec.c2w[f])
        name = f"frame_{f:04d}.png"
        cycles_render.render_frame(os.path.join(partial, name))
        names.append(name)
        if with_depth:
            depth_names.append(f"depth_{f:04d}.npy")
            np.save(os.path.join(partial, depth_names[-1]), cycles_render.take_depth(partial))
        if report:
            report("frame", scene=index, frame=f + 1, frames=frames)
    finished = time.perf_counter()
    meta = {
        "key": key,
        "seed": int(seed),
        "index": int(index),
        "kind": spec.kind,
        "path": spec.path,
        "width": width,
        "height": height,
        "K": spec.K.tolist(),
        "c2w_opencv": spec.c2w.tolist(),
        "frames": names,
        "depths": depth_names,  # z-depth maps (float32 .npy, scene units, 0 = no hit); empty without
        "render": {
            "samples": samples,
            "denoise": bool(denoise and cycles_render.denoiser_available()),
            "device": device,
            "build_seconds": round(built - started, 3),
            "render_seconds": round(finished - built, 3),
        },
    }
    with open(os.path.join(partial, CAMERAS_FILE), "w") as handle:
        json.dump(meta, handle, indent=1)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(partial, final)
    return final


def parse_args(argv):
    parser = argparse.ArgumentParser(prog="yonosplat_datagen", description="Render procedural scenes for YoNoSplat training.")
    parser.add_argument("--out", required=True, help="folder receiving one sub-folder per scene")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--first", type=int, default=0, help="index of the first scene")
    parser.add_argument("--count", type=int, default=1, help="number of scenes")
    parser.add_argument("--indices", default=None, help="comma-separated scene indices (instead of --first/--count)")
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--size", type=int, nargs="+", default=[224], metavar="PX",
                        help="image size: one number (square) or WIDTH HEIGHT")
    parser.add_argument("--samples", type=int, default=8, help="Cycles samples per pixel")
    parser.add_argument("--no-denoise", action="store_true", help="turn OpenImageDenoise off")
    parser.add_argument("--device", choices=["auto", "cpu"], default="auto", help="auto: a GPU if Cycles finds one")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    reporter = Reporter()
    try:
        import bpy  # noqa: F401  (the check the parent relies on)
    except ImportError as exc:
        reporter.send("error", message=f"bpy is not importable in {sys.executable}: {exc}")
        return 3
    if not bpy.app.background:  # every scene starts from factory settings: that would wipe a user's session
        reporter.send("error", message="the scene generator runs only in background Blender (blender --background)")
        return 3
    width, height = (args.size[0], args.size[0]) if len(args.size) == 1 else args.size[:2]
    from . import render as cycles_render
    from .scene import clear_scene

    clear_scene()
    device = "CPU" if args.device == "cpu" else cycles_render.enable_gpu()
    reporter.send("start", device=device, denoise=not args.no_denoise and cycles_render.denoiser_available())
    indices = ([int(i) for i in args.indices.split(",") if i.strip()] if args.indices is not None
               else range(args.first, args.first + args.count))
    for index in indices:
        started = time.perf_counter()
        folder = render_scene(args.out, args.seed, index, args.frames, width, height, args.samples,
                              not args.no_denoise, device, report=reporter.send)
        reporter.send("scene", scene=index, folder=folder, seconds=round(time.perf_counter() - started, 3))
    reporter.send("done")
    return 0
