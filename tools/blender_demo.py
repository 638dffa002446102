"""The demo's Blender step: the bundled sample scene as a .blend and a Cycles render, made by the add-on.

    .venv/bin/python tools/blender_demo.py out/demo                  # bpy as a module (a checkout's .venv)
    blender -b -P tools/blender_demo.py -- out/demo [--device cpu]   # or in Blender itself

Runs ``write_demo`` of the add-on's demo module: it reconstructs the samples through the
add-on's runner and writes scene.blend, render.png, rasterizer.png and demo.json into the
folder, then prints what it wrote. ``yonosplat demo`` (the backend alone) writes the
reconstruction's own files; tools/setup.sh runs both into out/demo. Uses the installed
YoNoSplat extension when it is enabled, otherwise the add-on from the repository this
script lives in.
"""

import argparse
import importlib
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # blender -P does not put the script's folder there
from blender_reconstruct import addon_package  # noqa: E402


def main() -> int:
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    parser = argparse.ArgumentParser(prog="tools/blender_demo.py", description=__doc__.splitlines()[0])
    parser.add_argument("out", help="output folder (the demo's, e.g. out/demo)")
    parser.add_argument("--checkpoint", default=None, help="model checkpoint (default: the bundled model)")
    parser.add_argument("--preset", default=None, help="an untrained network of this size instead (tests)")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--render-width", type=int, default=320, help="width of the Cycles render in pixels")
    parser.add_argument("--samples", type=int, default=1, help="Cycles samples per pixel")
    parser.add_argument("--views", type=int, default=None, help="use this many of the sample images")
    args = parser.parse_args(argv)
    demo = importlib.import_module(addon_package().__name__ + ".demo")
    written = demo.write_demo(args.out, checkpoint=args.checkpoint, preset=args.preset, device=args.device,
                              render_width=args.render_width, samples=args.samples, views=args.views)
    for key, value in written.items():
        print(f"{key}: {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
