"""Entry point: ``python -m yonosplat_datagen`` (a Python with bpy and this package installed) or
``blender --background --python datagen/yonosplat_datagen/__main__.py -- ARGS``."""

import os
import sys

if __package__ in (None, ""):  # run as a script file (Blender --python): import the package by path
    _DATAGEN = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    sys.path.insert(0, _DATAGEN)
    if os.path.isdir(os.path.join(_DATAGEN, "..", "backend", "yonosplat")):  # a checkout: its backend's core
        sys.path.insert(1, os.path.join(_DATAGEN, "..", "backend"))
    from yonosplat_datagen.generate import main
else:
    from .generate import main

if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    sys.exit(main(argv))
