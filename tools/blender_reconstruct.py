"""Reconstruct images into a .blend file with Blender's ``-P`` (for Blender builds or set-ups
where the ``-c yonosplat`` command is not available):

    blender -b -P tools/blender_reconstruct.py -- IMAGES... --out scene.blend [--zup]
        [--cameras transforms.json] [--checkpoint model.safetensors] [--views 8] [--device cpu]

Everything after ``--`` is the same as for ``blender -b -c yonosplat reconstruct``. Uses
the installed YoNoSplat extension when it is enabled, otherwise the add-on from the
repository this script lives in. Exits with the command's exit code (2 on bad input).
"""

import importlib
import os
import sys


def addon_package():
    for name in list(sys.modules):
        if name.endswith(".yonosplat.yonosplat_addon"):  # the enabled extension
            return sys.modules[name]
    repository = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if repository not in sys.path:
        sys.path.insert(0, repository)
    return importlib.import_module("yonosplat_addon")


def main() -> int:
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    cli = importlib.import_module(addon_package().__name__ + ".cli_command")
    return cli.main(["reconstruct", *argv])


if __name__ == "__main__":
    sys.exit(main())
