"""`yonosplat demo`: reconstruct the bundled sample images into --out.

The Blender scene and its Cycles render are the add-on's step, run as a script by a
Python that has bpy: ``tools/blender_demo.py OUT`` in a checkout (tools/setup.sh runs
both). The backend neither imports nor starts the add-on."""

from __future__ import annotations

import argparse
from pathlib import Path

SAMPLES = Path(__file__).resolve().parent.parent / "assets" / "samples" / "scene"  # package data
# What the add-on's demo step (tools/blender_demo.py) adds to the same folder: a rerun may replace them.
BLENDER_OUTPUTS = ("scene.blend", "render.png", "rasterizer.png", "demo.json")


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="reconstruct the bundled samples")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    p.add_argument("--checkpoint", default=None, help="model checkpoint (default: the bundled model)")
    p.add_argument("--device", default="auto")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .. import api
    from ..io.images import collect_inputs, load_images
    from ._progress import progress_bar
    from ..io.output_set import OutputSet
    from .reconstruct import OUTPUTS, cameras_from_transforms, warn_if_empty, write_outputs

    outputs = OutputSet(args.out, OUTPUTS + BLENDER_OUTPUTS)
    outputs.check()

    model = api.load_model(args.checkpoint, device=args.device)
    trained = model.info.get("trained", False)
    print(f"model: {model.info['name']}" + ("" if trained else "  (UNTRAINED: the demo shows the pipeline, "
                                                               "not a real reconstruction)"))
    images, names = load_images(collect_inputs([SAMPLES]))
    # Calibrated but pose-free: the samples' true intrinsics, the network predicts the poses.
    _, intrinsics = cameras_from_transforms(SAMPLES / "transforms.json", names)
    with progress_bar("demo") as update:
        recon = api.reconstruct(model, images, intrinsics=intrinsics, names=names, progress=update)
    warn_if_empty(recon)
    with outputs.staging() as folder:
        write_outputs(recon, folder)
    print(f"{recon.num_gaussians} Gaussians from {recon.num_views} views -> {args.out}/gaussians.ply")
    print(f"the Blender scene of the demo: python tools/blender_demo.py {args.out} in a checkout, with bpy "
          "(bash tools/setup.sh runs it)")
    return 0
