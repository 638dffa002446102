"""yonosplat.camera_path: one animated camera that flies through a reconstruction's cameras.

The path itself is the backend's (yonosplat.core.camera_path, numpy only), the same one
``yonosplat render --path`` renders: input camera i is reproduced exactly at its key
frame, positions and lenses move on smooth curves, rotations by SQUAD without flips.
Here it becomes a camera object keyed on every frame (location, quaternion rotation,
lens, shift), made the scene's camera, with the scene's frame range and fps set, so that
*Render > Render Animation* renders the fly-through.

Which cameras: the selected ones when two or more are selected, else those of the
collection of the active object (a reconstruction's collection holds its cameras and its
splats). Their order is the reconstruction's view order (the ``yonosplat_view`` property),
else their names in natural order.
"""

from __future__ import annotations

import re

import bpy
import numpy as np
from bpy.props import EnumProperty, IntProperty
from mathutils import Matrix
from yonosplat.core.camera_path import PATH_KINDS
from yonosplat.errors import InputError

from . import camera_convert, reporting, scene_builder, scene_cameras
from .splats import is_splat_object, splat_object_to_scene

_PATH_KIND_WORDS = {  # the panel's label and tooltip of each of core.camera_path.PATH_KINDS
    "cameras": ("Through Cameras", "An open path from the first camera to the last"),
    "loop": ("Closed Loop", "Through every camera and back to the first"),
    "orbit": ("Orbit", "One circle around the splats' centre at the cameras' mean distance and height"),
}
PATH_KIND_ITEMS = [(kind, *_PATH_KIND_WORDS[kind]) for kind in PATH_KINDS]
PATH_CAMERA_NAME = "YoNoSplat Path"
PATH_PROPERTY = "yonosplat_path"  # marks a path camera, so that a new path does not go through it


class YONOSPLAT_OT_camera_path(bpy.types.Operator):
    """Add one animated camera that flies through the reconstruction's cameras (or orbits its splats)"""

    bl_idname = "yonosplat.camera_path"
    bl_label = "Camera Path"
    bl_options = {"REGISTER", "UNDO"}

    kind: EnumProperty(name="Path", items=PATH_KIND_ITEMS, default="cameras")
    frames_per_camera: IntProperty(name="Frames per Camera", min=1, max=1000, default=24,
                                   description="Frames from one camera to the next")
    orbit_frames: IntProperty(name="Orbit Frames", min=3, max=10000, default=120,
                              description="Frames of one orbit")
    fps: IntProperty(name="Frame Rate", min=1, max=240, default=24)

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.prop(self, "kind")
        layout.prop(self, "orbit_frames" if self.kind == "orbit" else "frames_per_camera")
        layout.prop(self, "fps")

    def execute(self, context):
        try:
            camera = build_camera_path(context, self.kind, self.frames_per_camera, self.orbit_frames, self.fps)
        except Exception as exc:
            return reporting.report_failure(self, exc)
        scene = context.scene
        self.report({"INFO"}, f"YoNoSplat: camera '{camera.name}' flies frames {scene.frame_start}-"
                              f"{scene.frame_end} at {scene.render.fps} fps; Render Animation renders it")
        return {"FINISHED"}


def _natural_key(name: str) -> list:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def path_cameras(context) -> list[bpy.types.Object]:
    """The cameras a path goes through, in order (see the module's docstring)."""
    def usable(obj) -> bool:  # a camera, and not a path made before
        return obj.type == "CAMERA" and not obj.get(PATH_PROPERTY)

    selected = [o for o in context.selected_objects if usable(o)]
    if len(selected) < 2:
        active = context.active_object
        collections = active.users_collection if active is not None else ()
        selected = [o for c in collections for o in c.objects if usable(o)]
    return sorted(set(selected), key=lambda o: (o.get("yonosplat_view", 1 << 30), _natural_key(o.name)))


def _splats_near(context, cameras) -> bpy.types.Object | None:
    """The active splat object, else one in the cameras' collection."""
    if context.active_object is not None and is_splat_object(context.active_object):
        return context.active_object
    for camera in cameras:
        for collection in camera.users_collection:
            for obj in collection.objects:
                if is_splat_object(obj):
                    return obj
    return None


def build_camera_path(context, kind: str, frames_per_camera: int, orbit_frames: int, fps: int) -> bpy.types.Object:
    """Compute the path, then (only if that worked) add its keyed camera; returns the camera object."""
    from yonosplat.core.camera_path import make_path, splat_center

    scene = context.scene
    cameras = path_cameras(context)
    if kind != "orbit" and len(cameras) < 2:
        raise InputError(f"a camera path needs at least 2 cameras, found {len(cameras)}: select two or more "
                         "cameras, or make an object of a reconstruction's collection active")
    if not cameras:
        raise InputError("an orbit needs the reconstruction's cameras (for its distance and height): select them, "
                         "or make an object of a reconstruction's collection active")
    width, height = (int(round(v * scene.render.resolution_percentage / 100))
                     for v in (scene.render.resolution_x, scene.render.resolution_y))
    snapshots = {s.name: s for s in scene_cameras.snapshot_cameras(cameras)}
    c2w = np.stack([snapshots[o.name].c2w() for o in cameras])
    K = np.stack([snapshots[o.name].intrinsics(width, height) for o in cameras])
    center = None
    if kind == "orbit":
        splats = _splats_near(context, cameras)
        if splats is None:
            raise InputError("an orbit goes round a splat object: make one active, or keep it in the cameras' "
                             "collection")
        seen = splat_object_to_scene(splats)
        if len(seen.means) == 0:
            raise InputError(f"splat object {splats.name!r} has no splats to orbit")
        center = splat_center(seen.means, seen.opacities)
    path = make_path(kind, c2w, K, width, height, frames_per_camera, orbit_frames, center)

    with scene_builder.scene_transaction(scene):
        camera = _keyed_camera(scene, cameras[0].users_collection[0], path)
        scene.camera = camera
        scene.frame_start, scene.frame_end = 1, len(path)
        scene.frame_current = 1
        scene.render.fps, scene.render.fps_base = int(fps), 1.0
    return camera


def _keyed_camera(scene, collection, path) -> bpy.types.Object:
    data = bpy.data.cameras.new(PATH_CAMERA_NAME)
    obj = bpy.data.objects.new(PATH_CAMERA_NAME, data)
    obj[PATH_PROPERTY] = True
    collection.objects.link(obj)
    obj.rotation_mode = "QUATERNION"
    first = camera_convert.intrinsics_to_blender(path.K[0], path.width, path.height)
    data.sensor_fit, data.sensor_width = first.sensor_fit, first.sensor_width
    previous = None
    for index in range(len(path)):
        frame = index + 1
        matrix = Matrix(camera_convert.opencv_c2w_to_blender_matrix(path.c2w[index]).tolist())
        location, rotation, _ = matrix.decompose()
        if previous is not None:
            rotation.make_compatible(previous)  # neighbouring keys on the same side: Blender blends the short way
        previous = rotation
        obj.location, obj.rotation_quaternion = location, rotation
        settings = camera_convert.intrinsics_to_blender(path.K[index], path.width, path.height)
        data.lens, data.shift_x, data.shift_y = settings.lens, settings.shift_x, settings.shift_y
        for data_path in ("location", "rotation_quaternion"):
            obj.keyframe_insert(data_path, frame=frame)
        for data_path in ("lens", "shift_x", "shift_y"):
            data.keyframe_insert(data_path, frame=frame)
    return obj


classes = (YONOSPLAT_OT_camera_path,)

register, unregister = bpy.utils.register_classes_factory(classes)
