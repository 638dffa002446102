"""Random procedural materials (bpy): textured surfaces give the network something to match.

Each material is a Principled BSDF whose base colour comes from one procedural texture
(noise, voronoi, wave, checker, brick, magic) or a crop of one of Blender's bundled
studio photographs, pushed through a two- or three-colour ramp, with a bump map from the
same pattern and a random roughness. Texture coordinates are object space scaled by a
random frequency, so patterns have a size in metres and do not stretch with the mesh.
"""

from __future__ import annotations

import colorsys
import os

import bpy
import numpy as np

PATTERNS = ("noise", "voronoi", "wave", "checker", "brick", "magic", "photo")


def studio_photographs() -> list[str]:
    """Paths of the HDR photographs shipped with Blender (used as worlds and as textures)."""
    folder = bpy.utils.system_resource("DATAFILES", path="studiolights/world")
    if not folder or not os.path.isdir(folder):
        return []
    return sorted(os.path.join(folder, name) for name in os.listdir(folder) if name.endswith(".exr"))


def blender_image(path: str) -> bpy.types.Image:
    """Load an image once per scene (bpy caches by path when check_existing is set)."""
    return bpy.data.images.load(path, check_existing=True)


def random_colour(rng: np.random.Generator) -> tuple[float, float, float, float]:
    """A linear RGBA colour, mostly muted (as real interiors are) and sometimes saturated."""
    saturation = rng.uniform(0.0, 0.35) if rng.random() < 0.6 else rng.uniform(0.35, 0.9)
    r, g, b = colorsys.hsv_to_rgb(rng.random(), saturation, rng.uniform(0.08, 0.95))
    return (r, g, b, 1.0)


def contrasting_colours(rng: np.random.Generator):
    """Two colours whose brightness differs clearly: a pattern that fades into a flat
    colour gives the network nothing to match between views."""
    first = random_colour(rng)
    for _ in range(100):
        second = random_colour(rng)
        if abs(sum(second[:3]) - sum(first[:3])) / 3 > 0.2:
            break
    return first, second


def _pattern_node(nodes, rng: np.random.Generator, kind: str):
    """The texture node for ``kind`` with random settings; returns (node, scalar output socket)."""
    if kind == "noise":
        node = nodes.new("ShaderNodeTexNoise")
        node.inputs["Scale"].default_value = rng.uniform(1, 6)
        node.inputs["Detail"].default_value = rng.uniform(1, 8)
        node.inputs["Roughness"].default_value = rng.uniform(0.4, 0.75)
        node.inputs["Distortion"].default_value = rng.uniform(0, 2)
        return node, node.outputs["Fac"]
    if kind == "voronoi":
        node = nodes.new("ShaderNodeTexVoronoi")
        node.feature = str(rng.choice(["F1", "F2", "SMOOTH_F1", "DISTANCE_TO_EDGE"]))
        node.inputs["Scale"].default_value = rng.uniform(1.5, 8)
        node.inputs["Randomness"].default_value = rng.uniform(0.5, 1.0)
        return node, node.outputs["Distance"]
    if kind == "wave":
        node = nodes.new("ShaderNodeTexWave")
        node.wave_type = str(rng.choice(["BANDS", "RINGS"]))
        node.inputs["Scale"].default_value = rng.uniform(0.8, 5)
        node.inputs["Distortion"].default_value = rng.uniform(0, 12)
        node.inputs["Detail"].default_value = rng.uniform(0, 6)
        return node, node.outputs["Fac"]
    if kind == "checker":
        node = nodes.new("ShaderNodeTexChecker")
        node.inputs["Scale"].default_value = rng.uniform(1.5, 8)
        node.inputs["Color1"].default_value = (1, 1, 1, 1)
        node.inputs["Color2"].default_value = (0, 0, 0, 1)
        return node, node.outputs["Fac"]
    if kind == "brick":
        node = nodes.new("ShaderNodeTexBrick")
        node.inputs["Scale"].default_value = rng.uniform(1, 5)
        node.inputs["Mortar Size"].default_value = rng.uniform(0.005, 0.04)
        node.inputs["Color1"].default_value = (1, 1, 1, 1)
        node.inputs["Color2"].default_value = (0.6, 0.6, 0.6, 1)
        node.inputs["Mortar"].default_value = (0, 0, 0, 1)
        return node, node.outputs["Fac"]
    if kind == "magic":
        node = nodes.new("ShaderNodeTexMagic")
        node.turbulence_depth = int(rng.integers(1, 5))
        node.inputs["Scale"].default_value = rng.uniform(0.8, 4)
        node.inputs["Distortion"].default_value = rng.uniform(0.5, 3)
        return node, node.outputs["Fac"]
    raise ValueError(f"unknown pattern {kind!r}")


def _photo_node(nodes, rng: np.random.Generator, photos: list[str]):
    """An image texture from a studio photograph; returns (node, colour output socket)."""
    node = nodes.new("ShaderNodeTexImage")
    node.image = blender_image(str(rng.choice(photos)))
    node.extension = "REPEAT"
    node.projection = "BOX"  # object-space box mapping: no UVs needed
    node.projection_blend = 0.2
    return node, node.outputs["Color"]


def random_material(rng: np.random.Generator, name: str, photos: list[str] | None = None) -> bpy.types.Material:
    """A new node material with a random textured look."""
    photos = photos or []
    kinds = PATTERNS if photos else PATTERNS[:-1]
    kind = str(rng.choice(kinds))
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = nodes.get("Principled BSDF") or nodes.new("ShaderNodeBsdfPrincipled")

    coords = nodes.new("ShaderNodeTexCoord")
    mapping = nodes.new("ShaderNodeMapping")
    # Pattern repeats per metre (times the texture's own scale): a few per metre, so that a
    # 224-pixel view of a wall 3 m away shows detail without aliasing into noise.
    frequency = rng.uniform(0.2, 1.2)
    mapping.inputs["Scale"].default_value = (frequency,) * 3
    mapping.inputs["Location"].default_value = tuple(rng.uniform(-10, 10, 3))
    mapping.inputs["Rotation"].default_value = tuple(rng.uniform(0, np.pi, 3))
    links.new(coords.outputs["Object"], mapping.inputs["Vector"])

    if kind == "photo":
        texture, colour_out = _photo_node(nodes, rng, photos)
        links.new(mapping.outputs["Vector"], texture.inputs["Vector"])
        # The photographs are HDR: tone them down into a reflectance range and tint them.
        tone = nodes.new("ShaderNodeMix")
        tone.data_type = "RGBA"
        tone.blend_type = "MULTIPLY"
        tone.inputs["Factor"].default_value = 1.0
        links.new(colour_out, tone.inputs["A"])
        tone.inputs["B"].default_value = tuple(c * rng.uniform(0.3, 0.8) for c in random_colour(rng)[:3]) + (1,)
        clamp = nodes.new("ShaderNodeRGBCurve")  # gentle roll-off of the brightest parts
        links.new(tone.outputs["Result"], clamp.inputs["Color"])
        links.new(clamp.outputs["Color"], bsdf.inputs["Base Color"])
        scalar_out = texture.outputs["Color"]
    else:
        texture, scalar_out = _pattern_node(nodes, rng, kind)
        links.new(mapping.outputs["Vector"], texture.inputs["Vector"])
        ramp = nodes.new("ShaderNodeValToRGB")
        elements = ramp.color_ramp.elements
        elements[0].color, elements[1].color = contrasting_colours(rng)
        elements[0].position, elements[1].position = rng.uniform(0, 0.4), rng.uniform(0.6, 1.0)
        if rng.random() < 0.5:
            middle = elements.new(rng.uniform(0.4, 0.6))
            middle.color = random_colour(rng)
        if rng.random() < 0.3:
            ramp.color_ramp.interpolation = "CONSTANT"  # hard-edged patterns
        links.new(scalar_out, ramp.inputs["Fac"])
        links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])

    # Mostly matte: sharp highlights of small lamps on bumpy surfaces sparkle at low sample
    # counts, and view-dependent shine is hard for a view-independent-colour model to fit.
    bsdf.inputs["Roughness"].default_value = rng.uniform(0.45, 1.0)
    bsdf.inputs["Metallic"].default_value = rng.uniform(0.5, 0.9) if rng.random() < 0.07 else 0.0
    if rng.random() < 0.7:
        bump = nodes.new("ShaderNodeBump")
        bump.inputs["Strength"].default_value = rng.uniform(0.05, 0.4)
        links.new(scalar_out, bump.inputs["Height"])
        links.new(bump.outputs["Normal"], bsdf.inputs["Normal"])
    return mat
