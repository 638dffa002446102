"""`yonosplat demo`: reconstruct the bundled sample images and, when bpy and the YoNoSplat
add-on (``yonosplat_addon``) are importable, build the Blender scene and a Cycles render of it.

The backend never locates the add-on itself: a checkout's .venv (tools/setup.sh) makes it
importable, and anywhere else the scene step is skipped."""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

SAMPLES = Path(__file__).resolve().parent.parent / "assets" / "samples" / "scene"  # package data
ADDON = "yonosplat_addon"  # known only by module name: imported when installed, never found by path


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="reconstruct the bundled samples (and build a Blender scene)")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    p.add_argument("--checkpoint", default=None, help="model checkpoint (default: the bundled model)")
    p.add_argument("--device", default="auto")
    p.add_argument("--no-blender", action="store_true", help="skip the Blender scene and render")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .. import api
    from ..io.images import collect_inputs, load_images
    from ._progress import progress_bar
    from ..io.output_set import OutputSet
    from .reconstruct import OUTPUTS, match_cameras, warn_if_empty, write_outputs

    outputs = OutputSet(args.out, OUTPUTS + ("scene.blend", "render.png", "rasterizer.png", "demo.json"))
    outputs.check()

    model = api.load_model(args.checkpoint, device=args.device)
    trained = model.info.get("trained", False)
    print(f"model: {model.info['name']}" + ("" if trained else "  (UNTRAINED: the demo shows the pipeline, "
                                                               "not a real reconstruction)"))
    images, names = load_images(collect_inputs([SAMPLES]))
    # Calibrated but pose-free: the samples' true intrinsics, the network predicts the poses.
    _, intrinsics = match_cameras(SAMPLES / "transforms.json", names)
    with progress_bar("demo") as update:
        scene = api.reconstruct(model, images, intrinsics=intrinsics, names=names, progress=update)
    warn_if_empty(scene)
    with outputs.staging() as folder:
        write_outputs(scene, folder)
    print(f"{scene.num_gaussians} Gaussians from {scene.num_views} views -> {args.out}/gaussians.ply")

    if args.no_blender:
        return 0
    # The scene step runs in a child of this same Python, so what it imports must be findable here.
    missing = [name for name in ("bpy", ADDON) if not _importable(name)]
    if missing:
        print(f"skipped the Blender scene: {' and '.join(missing)} not importable in {sys.executable}; it needs "
              f"bpy (pip install bpy==5.0.1) and the YoNoSplat add-on importable as {ADDON} "
              "(as in a checkout's .venv made by tools/setup.sh)")
        return 0
    # bpy runs in its own process so its state (and memory) stays out of this one.
    code = ("import importlib, json, sys; write_demo = importlib.import_module(sys.argv[1]).write_demo; "
            "print(json.dumps(write_demo(sys.argv[2], checkpoint=sys.argv[3] or None, device=sys.argv[4]), default=str))")
    done = subprocess.run([sys.executable, "-c", code, f"{ADDON}.demo", str(args.out.resolve()),
                           args.checkpoint or "", args.device], capture_output=True, text=True)
    if done.returncode != 0:
        print(done.stderr[-3000:], file=sys.stderr)
        print("the Blender step of the demo failed (see above)", file=sys.stderr)
        return 1
    written = json.loads(done.stdout.strip().splitlines()[-1])
    for key, value in written.items():
        print(f"{key}: {value}")
    return 0


def _importable(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except ValueError:  # a module already in sys.modules without a spec
        return False
