"""YoNoSplat: feedforward 3D Gaussian splatting from posed or unposed images.

    import yonosplat
    model = yonosplat.load_model()                 # bundled default model, or a checkpoint path
    recon = yonosplat.reconstruct(model, ["a.jpg", "b.jpg"])   # recon.scene: the Gaussians, recon.cameras
    yonosplat.io.ply.write_ply("scene.ply", recon.scene)

The package imports lazily: ``yonosplat.io`` and ``yonosplat.reconstruction`` need only
numpy, so Blender can use them without torch; the network loads on first use.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_LAZY = {
    "load_model": "yonosplat.api",
    "reconstruct": "yonosplat.api",
    "Reconstruction": "yonosplat.reconstruction",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'yonosplat' has no attribute {name!r}")


__all__ = sorted(_LAZY) + ["__version__"]
