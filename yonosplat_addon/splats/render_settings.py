"""Scene settings under which Blender's render of splats matches a 3DGS rasterizer.

3DGS composites display-encoded colours directly. Blender composites in linear light
and then applies a view transform, so:
- view transform 'Raw' (no tone curve, no sRGB encode): the emission value written
  to the PNG is the 3DGS colour, and soft edges blend in the same space as in 3DGS.
  (Emitting the sRGB-to-linear colour under 'Standard' blends edges in linear light
  and loses about 18 dB against the rasterizer.)
- a 1-pixel box pixel filter; with one sample Cycles samples the pixel centre, as a
  rasterizer does;
- enough transparent bounces for deep stacks of overlapping splats, and no Russian
  roulette on them (it randomly cuts paths through faint splats: the main noise);
- no denoising and no dithering of the 8-bit output, both of which change pixels;
- optionally a black world, the rasterizer's default background.

Blender's native splats (5.3+) are composited by Blender itself in linear light, with
colours decoded from sRGB: for them the view transform 'Standard' (sRGB encode) is
the one that brings the result back to display values ("native=True").
"""

from __future__ import annotations

import bpy

WORLD_NAME = "YoNoSplat Black"


def apply_splat_render_settings(scene: bpy.types.Scene, black_world: bool = True, samples: int = 1,
                                transparent_bounces: int = 1024, native: bool = False) -> None:
    """Set colour management, Cycles sampling/filtering and (optionally) the world for splats.

    samples=1 samples each pixel at its centre, as a rasterizer does: the render then
    matches it to within 8-bit rounding. More samples anti-alias (average the pixel
    area), which looks smoother but differs from a rasterizer's point samples where
    splats are smaller than a pixel.
    """
    view = scene.view_settings
    view.view_transform = "Standard" if native else "Raw"
    view.look = "None"
    view.exposure = 0.0
    view.gamma = 1.0
    view.use_curve_mapping = False
    scene.render.dither_intensity = 0.0
    scene.render.film_transparent = False
    scene.render.image_settings.color_management = "FOLLOW_SCENE"

    cycles = scene.cycles
    cycles.samples = int(samples)
    cycles.use_adaptive_sampling = False
    cycles.use_denoising = False
    cycles.pixel_filter_type = "BOX"
    cycles.filter_width = 1.0
    cycles.transparent_max_bounces = int(transparent_bounces)
    # Without this, Russian roulette randomly ends paths through stacks of faint splats,
    # the dominant noise of splat renders.
    cycles.min_transparent_bounces = int(transparent_bounces)

    if black_world:
        world = bpy.data.worlds.get(WORLD_NAME) or bpy.data.worlds.new(WORLD_NAME)
        world.use_nodes = True
        background = world.node_tree.nodes.get("Background")
        if background is not None:
            background.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
            background.inputs["Strength"].default_value = 0.0
        world.color = (0.0, 0.0, 0.0)
        scene.world = world
