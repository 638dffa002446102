"""The panel's settings (one PropertyGroup on each scene) and the last run's state."""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty
from yonosplat.options import RANGES

from .splats import SPLAT_STYLES

# The panel's numeric fields take the ranges the command line and the worker check.
_PRUNE_MIN, _PRUNE_MAX = RANGES["prune_threshold"].blender_limits
_DENSITY_MIN, _DENSITY_MAX = RANGES["preview_density"].blender_limits

INPUT_MODES = [
    ("FOLDER", "Folder", "Every image in a folder"),
    ("FILES", "Files", "Chosen image files"),
    ("VIDEO", "Video", "Frames sampled evenly from a video"),
]
MODEL_SOURCES = [
    ("DEFAULT", "Default", "The model bundled with the add-on (or the downloaded official weights)"),
    ("CHECKPOINT", "Checkpoint", "A checkpoint file or folder of your own"),
]
DEVICES = [
    ("auto", "Auto", "The GPU if PyTorch sees one, else the CPU"),
    ("cpu", "CPU", "Always the CPU"),
    ("cuda", "CUDA", "An NVIDIA GPU"),
    ("mps", "Apple GPU", "Metal on Apple silicon"),
]


class YONOSPLAT_PG_settings(bpy.types.PropertyGroup):
    input_mode: EnumProperty(name="Input", items=INPUT_MODES, default="FOLDER")
    directory: StringProperty(name="Folder", subtype="DIR_PATH", description="Folder of input images")
    file_list: StringProperty(
        name="Files", description="Input image files, one path per line (use the file browser button)"
    )
    video_path: StringProperty(name="Video", subtype="FILE_PATH", description="Input video file")
    views: IntProperty(
        name="Views", default=0, min=0, max=int(RANGES["views"].high), soft_max=32,
        description="How many views to sample evenly from the input (0: all images, 8 frames of a video)",
    )
    use_scene_poses: BoolProperty(
        name="Known Poses", default=False,
        description="Use the selected scene cameras as known poses (matched to images by name, else by order)",
    )
    use_scene_intrinsics: BoolProperty(
        name="Known Intrinsics", default=False,
        description="Use the selected scene cameras' lens and shift as known intrinsics",
    )
    model_source: EnumProperty(name="Model", items=MODEL_SOURCES, default="DEFAULT")
    checkpoint: StringProperty(name="Checkpoint", subtype="FILE_PATH", description="Model checkpoint (.safetensors or folder)")
    device: EnumProperty(name="Device", items=DEVICES, default="auto")
    prune_threshold: FloatProperty(
        name="Prune Below", default=0.005, min=_PRUNE_MIN, max=_PRUNE_MAX, precision=4, step=0.1,
        description="Drop Gaussians whose opacity is below this value",
    )
    preview_density: FloatProperty(
        name="Preview Density", default=0.2, min=_DENSITY_MIN, max=_DENSITY_MAX, subtype="FACTOR",
        description="Fraction of splats drawn in the viewport; renders always use all of them",
    )
    splat_style: EnumProperty(
        name="Splat Style", items=SPLAT_STYLES, default="AUTO",
        description="How the Gaussians are drawn: Blender's native splats (5.3+) or a geometry-nodes splat mesh",
    )
    z_up: BoolProperty(
        name="Z-Up", default=True,
        description="Turn the reconstruction's OpenCV world (y down) into Blender's Z-up "
        "(a -90 degree rotation about X); ignored when poses come from scene cameras",
    )

    # State of the current / last run, shown by the panel (not saved as settings).
    running: BoolProperty(default=False, options={"SKIP_SAVE"})
    progress: FloatProperty(default=0.0, min=0.0, max=1.0, subtype="FACTOR", options={"SKIP_SAVE"})
    stage: StringProperty(default="", options={"SKIP_SAVE"})
    last_summary: StringProperty(name="Last Result", default="")


def settings(context) -> YONOSPLAT_PG_settings:
    return context.scene.yonosplat


classes = (YONOSPLAT_PG_settings,)

_register_classes, _unregister_classes = bpy.utils.register_classes_factory(classes)


def register():
    _register_classes()
    bpy.types.Scene.yonosplat = bpy.props.PointerProperty(type=YONOSPLAT_PG_settings)


def unregister():
    del bpy.types.Scene.yonosplat
    _unregister_classes()
