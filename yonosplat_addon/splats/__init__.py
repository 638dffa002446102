"""The Gaussian splat object in Blender: build it from a GaussianScene, read it back, render it right.

Two styles of object:
- GEOMETRY_NODES: a mesh with one vertex per Gaussian, drawn as camera-facing splats by
  a geometry-nodes modifier (every supported Blender; matches a 3DGS rasterizer in Cycles);
- NATIVE: Blender's own GAUSSIAN_SPLAT point cloud (5.3 and later).

- build_splats(name, collection, scene, style, preview_density)
- splat_object_to_scene(obj): the GaussianScene the user sees, in world space, either style
- apply_splat_render_settings(scene): colour and Cycles settings that match 3DGS
"""

from __future__ import annotations

from .build import add_splat_modifier, build_splat_object
from .export import is_splat_object, splat_object_to_scene
from .native import build_native_splat_object, is_native_splat_object, native_splats_available
from .render_settings import apply_splat_render_settings

SPLAT_STYLES = [
    ("AUTO", "Auto", "Native splats where Blender has them (5.3 and later), else geometry nodes"),
    ("NATIVE", "Native", "Blender's own Gaussian splat point cloud (Blender 5.3 and later)"),
    ("GEOMETRY_NODES", "Geometry Nodes", "A mesh drawn as camera-facing splats by a geometry-nodes modifier; "
     "in Cycles it matches a 3DGS rasterizer (view transform Raw)"),
]


def resolve_style(style: str) -> str:
    """AUTO -> NATIVE or GEOMETRY_NODES for this Blender; the others unchanged."""
    if style == "AUTO":
        return "NATIVE" if native_splats_available() else "GEOMETRY_NODES"
    if style not in ("NATIVE", "GEOMETRY_NODES"):
        raise ValueError(f"unknown splat style {style!r}; use AUTO, NATIVE or GEOMETRY_NODES")
    return style


def build_splats(name, collection, gaussians, style: str = "AUTO", preview_density: float = 0.2):
    """A splat object of ``style`` (see SPLAT_STYLES) holding a GaussianScene (a Reconstruction's ``.scene``)."""
    if resolve_style(style) == "NATIVE":
        return build_native_splat_object(name, collection, gaussians)
    return build_splat_object(name, collection, gaussians, preview_density=preview_density)


__all__ = ["SPLAT_STYLES", "build_splats", "resolve_style", "build_splat_object", "build_native_splat_object",
           "add_splat_modifier", "splat_object_to_scene", "is_splat_object", "is_native_splat_object",
           "native_splats_available", "apply_splat_render_settings"]
