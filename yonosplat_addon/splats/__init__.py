"""The Gaussian splat object in Blender: build it from arrays, read it back, render it right.

- build_splat_object(name, collection, means, scales, rotations, opacities, sh, preview_density)
- splat_object_to_arrays(obj): world-space arrays of what the user sees
- apply_splat_render_settings(scene): colour and Cycles settings that match 3DGS
"""

from .build import add_splat_modifier, build_splat_object
from .export import is_splat_object, splat_object_to_arrays
from .render_settings import apply_splat_render_settings

__all__ = ["build_splat_object", "add_splat_modifier", "splat_object_to_arrays", "is_splat_object",
           "apply_splat_render_settings"]
