"""The splat material: emission of the 3DGS colour, mixed with transparency by the
Gaussian falloff alpha = min(0.99, opacity * exp(-r^2 / 2)), as the 3DGS rasterizer does.

r^2 comes from the splat's `splat_uv` times its `splat_extent` (sigma units); opacity and
`splat_color` (SH evaluated towards the active camera by the node tree) come from the
instance, i.e. the point the quad was instanced on.
"""

from __future__ import annotations

import bpy

from . import names
from .graph import NodeGraph

# 3DGS drops contributions below 1/255; matching it keeps faint tails identical.
MIN_ALPHA = 1.0 / 255.0
MAX_ALPHA = 0.99


def get_or_build_material() -> bpy.types.Material:
    existing = bpy.data.materials.get(names.MATERIAL_NAME)
    if existing is not None and existing.get(names.VERSION_PROPERTY) == names.SHADING_VERSION:
        return existing
    material = bpy.data.materials.new(names.MATERIAL_NAME)
    material[names.VERSION_PROPERTY] = names.SHADING_VERSION
    material.use_nodes = True
    # EEVEE sorts blended surfaces per object, and every splat is an instance of its own, so
    # "Blended" composites the splats back to front in one sample, as a 3DGS rasterizer does.
    # ("Dithered" would need many samples to converge and stays noisy.)
    material.surface_render_method = "BLENDED"
    material.use_transparency_overlap = False
    # Cycles: the splats are not light sources. Sampling them as emitters would build a
    # light tree over every splat for each render and add nothing to the splats themselves.
    _set_if_present(getattr(material, "cycles", None), "emission_sampling", "NONE")
    _build(material.node_tree)
    return material


def _set_if_present(settings, name: str, value) -> None:
    if settings is not None and hasattr(settings, name):
        setattr(settings, name, value)


def _build(tree: bpy.types.NodeTree) -> None:
    tree.nodes.clear()
    g = NodeGraph(tree)
    uv = g.node("ShaderNodeAttribute", attribute_type="GEOMETRY", attribute_name=names.SPLAT_UV).outputs["Vector"]
    opacity = g.node("ShaderNodeAttribute", attribute_type="INSTANCER", attribute_name=names.OPACITY).outputs["Fac"]
    colour = g.node("ShaderNodeAttribute", attribute_type="INSTANCER", attribute_name=names.SPLAT_COLOR).outputs["Vector"]
    extent = g.node("ShaderNodeAttribute", attribute_type="INSTANCER", attribute_name=names.SPLAT_EXTENT).outputs["Fac"]
    u, v, _ = g.separate_xyz(uv)
    radius_sq = g.mul(g.add(g.mul(u, u), g.mul(v, v)), g.mul(extent, extent))  # in sigma^2
    falloff = g.math("EXPONENT", g.mul(radius_sq, -0.5))
    alpha = g.math("MINIMUM", g.mul(opacity, falloff), MAX_ALPHA)
    visible = g.math("GREATER_THAN", alpha, MIN_ALPHA - 1e-7)
    alpha = g.mul(alpha, visible)

    emission = g.node("ShaderNodeEmission", {"Color": colour, "Strength": 1.0})
    transparent = g.node("ShaderNodeBsdfTransparent", {"Color": (1.0, 1.0, 1.0, 1.0)})
    mix = g.node("ShaderNodeMixShader", {"Fac": alpha})
    g.links.new(transparent.outputs[0], mix.inputs[1])
    g.links.new(emission.outputs[0], mix.inputs[2])
    output = g.node("ShaderNodeOutputMaterial")
    g.links.new(mix.outputs[0], output.inputs["Surface"])

