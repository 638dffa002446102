"""`yonosplat demo`: reconstruct the bundled sample images and, when bpy is available,
build the Blender scene and a Cycles render of it."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

SAMPLES = Path(__file__).resolve().parent.parent / "assets" / "samples" / "scene"
REPO_ROOT = Path(__file__).resolve().parents[3]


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

    outputs = OutputSet(args.out, OUTPUTS + ("scene.blend", "render.png", "demo.json"))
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
    try:
        import importlib.util
        has_bpy = importlib.util.find_spec("bpy") is not None
    except ValueError:
        has_bpy = False
    if not has_bpy:
        print("bpy is not installed in this Python: skipped the Blender scene (pip install bpy==5.0.1)")
        return 0
    # bpy runs in its own process so its state (and memory) stays out of this one.
    code = ("import json, sys; sys.path.insert(0, sys.argv[1]); from yonosplat_addon.demo import write_demo; "
            "print(json.dumps(write_demo(sys.argv[2], checkpoint=sys.argv[3] or None, device=sys.argv[4]), default=str))")
    done = subprocess.run([sys.executable, "-c", code, str(REPO_ROOT), str(args.out.resolve()),
                           args.checkpoint or "", args.device], capture_output=True, text=True)
    if done.returncode != 0:
        print(done.stderr[-3000:], file=sys.stderr)
        print("the Blender step of the demo failed (see above)", file=sys.stderr)
        return 1
    written = json.loads(done.stdout.strip().splitlines()[-1])
    for key, value in written.items():
        print(f"{key}: {value}")
    return 0
