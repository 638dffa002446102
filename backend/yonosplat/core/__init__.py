"""The project's shared core, free of bpy and usable without torch: one Gaussian scene
type, one camera type, and the rotation, pose and SH maths they need (numpy and torch).

Everything else builds on it: io/ (file formats), render/, model/, api, commands/,
worker/ and the Blender add-on. See docs/architecture.md.
"""

from .cameras import Cameras
from .scene import GaussianScene, GaussianTransform

__all__ = ["Cameras", "GaussianScene", "GaussianTransform"]
