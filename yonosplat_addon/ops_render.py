"""yonosplat.render_settings: set the scene up to render splats, for a quick look or the final frame.

A thin operator over splats.apply_splat_render_settings (colour management, samples,
pixel filter, transparent bounces, a black world), so that a user gets from the panel
what scripts get from the function. Which colour settings depend on the splat style:
Blender's own splats blend in linear light and want 'Standard', the geometry-nodes
splats 'Raw' (see splats/render_settings.py); the style is read from the active splat
object, else from the scene's splat objects.
"""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, IntProperty

from . import reporting
from .splats import apply_splat_render_settings, is_native_splat_object, is_splat_object

# EEVEE blends the geometry-nodes splats back to front in one sample; Blender's own splats
# need more to converge (tests/test_addon_render.py renders both at these counts).
QUICK_LOOK_SAMPLES = {"GEOMETRY_NODES": 1, "NATIVE": 16}

PURPOSES = [
    ("QUICK_LOOK", "Quick Look (EEVEE)",
     "EEVEE: what Material Preview and Rendered shading show, and a fast F12"),
    ("FINAL", "Final Frame (Cycles)", "Cycles with the samples below: the exact compositing, slower"),
]


def scene_splat_objects(context) -> list[bpy.types.Object]:
    """The active splat object first, then the scene's other splat objects."""
    found = [o for o in context.scene.objects if is_splat_object(o)]
    active = context.active_object
    if active in found:
        found.remove(active)
        found.insert(0, active)
    return found


class YONOSPLAT_OT_render_settings(bpy.types.Operator):
    """Set the scene's engine, colour management and sampling to render Gaussian splats faithfully"""

    bl_idname = "yonosplat.render_settings"
    bl_label = "Splat Render Settings"
    bl_options = {"REGISTER", "UNDO"}

    purpose: EnumProperty(name="For", items=PURPOSES, default="QUICK_LOOK")
    samples: IntProperty(name="Samples", min=1, max=4096, default=4,
                         description="Cycles samples for the final frame; 1 samples each pixel at its centre, "
                                     "as a splat rasterizer does, more anti-alias")
    black_world: BoolProperty(name="Black World", default=True,
                              description="A black background, as the splats were reconstructed against")

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.prop(self, "purpose")
        if self.purpose == "FINAL":
            layout.prop(self, "samples")
        layout.prop(self, "black_world")

    def execute(self, context):
        splat_objects = scene_splat_objects(context)
        native = bool(splat_objects) and is_native_splat_object(splat_objects[0])
        if self.purpose == "QUICK_LOOK":
            engine, samples = "EEVEE", QUICK_LOOK_SAMPLES["NATIVE" if native else "GEOMETRY_NODES"]
        else:
            engine, samples = "CYCLES", self.samples
        try:
            apply_splat_render_settings(context.scene, black_world=self.black_world, samples=samples,
                                        native=native, engine=engine)
        except Exception as exc:
            return reporting.report_failure(self, exc)
        style = "native" if native else "geometry-nodes"
        self.report({"INFO"}, f"YoNoSplat: {context.scene.render.engine}, {samples} sample(s), "
                              f"view transform {context.scene.view_settings.view_transform} for {style} splats")
        return {"FINISHED"}


classes = (YONOSPLAT_OT_render_settings,)

register, unregister = bpy.utils.register_classes_factory(classes)
