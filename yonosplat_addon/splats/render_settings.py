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

EEVEE draws the geometry-nodes splats with the material's "Blended" render method: it
sorts every instance (every splat) by depth and blends them in one sample, which is
what a rasterizer does, so one sample is also EEVEE's exact setting. The same settings
serve the viewport's Material Preview and Rendered shading.
"""

from __future__ import annotations

import bpy
from yonosplat.errors import InputError

WORLD_NAME = "YoNoSplat Black"
# Engine names across releases: EEVEE is BLENDER_EEVEE_NEXT in 4.2-4.5 and BLENDER_EEVEE from 5.0.
ENGINE_ALIASES = {"CYCLES": ("CYCLES",), "EEVEE": ("BLENDER_EEVEE", "BLENDER_EEVEE_NEXT"),
                  "WORKBENCH": ("BLENDER_WORKBENCH",)}


def apply_splat_render_settings(scene: bpy.types.Scene, black_world: bool = True, samples: int = 1,
                                transparent_bounces: int = 256, native: bool = False,
                                engine: str | None = None) -> None:
    """Set colour management, Cycles and EEVEE sampling/filtering and (optionally) the world for splats.

    samples=1 samples each pixel at its centre, as a rasterizer does: the render then
    matches it to within 8-bit rounding. More samples anti-alias (average the pixel
    area), which looks smoother but differs from a rasterizer's point samples where
    splats are smaller than a pixel.

    transparent_bounces: how many splats one Cycles ray may pass through before it stops.
    Every layer costs the same, so render time grows with it; what the layers beyond it
    would have added is lost (benchmarks/results/splat_render.md gives the trade on a real
    reconstruction).

    engine: None keeps the scene's engine; "CYCLES", "EEVEE" (whatever this release calls
    it) or an engine's exact name selects it. One this Blender lacks is an InputError.
    """
    if engine is not None:
        set_render_engine(scene, engine)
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

    eevee = scene.eevee
    eevee.taa_render_samples = int(samples)
    if hasattr(eevee, "use_taa_reprojection"):  # viewport: no smearing of the splats while orbiting
        eevee.use_taa_reprojection = False
    scene.render.use_motion_blur = False

    if black_world:
        world = bpy.data.worlds.get(WORLD_NAME) or bpy.data.worlds.new(WORLD_NAME)
        world.use_nodes = True
        background = world.node_tree.nodes.get("Background")
        if background is not None:
            background.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
            background.inputs["Strength"].default_value = 0.0
        world.color = (0.0, 0.0, 0.0)
        scene.world = world


def set_render_engine(scene: bpy.types.Scene, engine: str) -> str:
    """Select ``engine`` ("CYCLES", "EEVEE", "WORKBENCH" or an exact engine name); returns the name set."""
    candidates = ENGINE_ALIASES.get(engine.upper(), (engine,))
    previous = scene.render.engine
    for name in candidates:
        try:
            scene.render.engine = name
        except TypeError:  # not an engine of this release
            continue
        return name
    scene.render.engine = previous
    raise InputError(f"render engine {engine!r} is not available in Blender {bpy.app.version_string}; "
                     f"use 'CYCLES' or 'EEVEE' (the name this release gives EEVEE is found for you)")
