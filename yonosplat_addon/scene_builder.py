"""Turn a finished reconstruction into Blender data (main thread only).

One new collection named after the input holds one camera per used view (unless the
poses came from scene cameras, which stay where they are) and the Gaussian object
made by ``splats.build_splats`` (native or geometry-nodes style). Everything is created inside ``SceneTransaction``:
if anything fails half-way, every datablock created so far is removed and the scene's
render settings are restored, so a failed run leaves the file exactly as it was.
"""

from __future__ import annotations

import os
from contextlib import contextmanager

import bpy
import numpy as np
from mathutils import Matrix
from yonosplat.errors import InputError

from . import camera_convert

# The bpy.data collections a build can add to (checked before and after).
_TRACKED_DATA = (
    "objects", "meshes", "cameras", "images", "collections", "materials",
    "node_groups", "pointclouds", "textures",
)


@contextmanager
def scene_transaction(scene: bpy.types.Scene):
    """Undo everything created in the block if it raises (datablocks and render size)."""
    before = {attr: {id_.as_pointer() for id_ in getattr(bpy.data, attr)} for attr in _TRACKED_DATA}
    render = scene.render
    saved_render = (render.resolution_x, render.resolution_y, render.resolution_percentage)
    saved_camera = scene.camera
    try:
        yield
    except BaseException:
        # Objects first so nothing still uses the data removed after them.
        for attr in _TRACKED_DATA:
            data = getattr(bpy.data, attr)
            for id_ in [i for i in data if i.as_pointer() not in before[attr]]:
                data.remove(id_)
        render.resolution_x, render.resolution_y, render.resolution_percentage = saved_render
        scene.camera = saved_camera
        raise


def collection_name_for(inputs: list[str]) -> str:
    """A folder's name, a video's or single image's stem, or the common folder of several files."""
    paths = [os.path.normpath(os.fspath(p)) for p in inputs]
    if len(paths) == 1:
        path = paths[0]
        name = os.path.basename(path) if os.path.isdir(path) else os.path.splitext(os.path.basename(path))[0]
    else:
        name = os.path.basename(os.path.commonpath(paths)) if paths else ""
    return name or "YoNoSplat"


def build_result(
    scene: bpy.types.Scene,
    outcome,
    name: str,
    z_up: bool = False,
    preview_density: float = 1.0,
    poses_from_scene: bool = False,
    splat_style: str = "AUTO",
) -> bpy.types.Collection:
    """Create the collection, cameras and splat object for a runner.ReconstructionOutcome."""
    from .splats import build_splats

    recon = outcome.reconstruction
    # Z-up only re-orients the network's own OpenCV world; given scene poses are already Blender's.
    world = camera_convert.ZUP_FROM_OPENCV if (z_up and not poses_from_scene) else np.eye(4)

    with scene_transaction(scene):
        collection = bpy.data.collections.new(name)
        scene.collection.children.link(collection)
        if not poses_from_scene:
            cameras = [
                _add_camera(collection, recon, view, outcome, world) for view in range(recon.num_views)
            ]
            width, height = (int(v) for v in recon.image_sizes[0])
            scene.render.resolution_x, scene.render.resolution_y = width, height
            scene.render.resolution_percentage = 100
            if cameras and scene.camera is None:
                scene.camera = cameras[0]
        splat = build_splats(f"{name} splats", collection, recon.scene, style=splat_style,
                             preview_density=preview_density)
        splat.matrix_world = Matrix(world.tolist())
        splat["yonosplat_views"] = recon.num_views
        for key in ("model", "device"):
            if key in recon.info:
                splat[f"yonosplat_{key}"] = str(recon.info[key])
    return collection


def _add_camera(collection, recon, view: int, outcome, world: np.ndarray) -> bpy.types.Object:
    view_name = outcome.names[view] if view < len(outcome.names) else f"view {view}"
    width, height = (int(v) for v in recon.image_sizes[view])
    try:
        settings = camera_convert.intrinsics_to_blender(recon.intrinsics[view], width, height)
    except ValueError as exc:
        raise InputError(f"the model returned unusable intrinsics for {view_name} ({exc}); "
                         "give known intrinsics (selected cameras, or a camera file) or use a trained model") from exc
    cam = bpy.data.cameras.new(view_name)
    apply_camera_settings(cam, settings)
    obj = bpy.data.objects.new(view_name, cam)
    obj.matrix_world = Matrix((world @ camera_convert.opencv_c2w_to_blender_matrix(recon.c2w[view])).tolist())
    obj["yonosplat_image"] = view_name
    obj["yonosplat_view"] = view  # the input order, which a camera path follows
    collection.objects.link(obj)
    image = _view_image(outcome, view, view_name)
    if image is not None:
        cam.show_background_images = True
        background = cam.background_images.new()
        background.image = image
        background.alpha = 1.0
    return obj


def apply_camera_settings(cam: bpy.types.Camera, settings: camera_convert.BlenderCameraSettings) -> None:
    cam.type = "PERSP"
    cam.sensor_fit = settings.sensor_fit
    cam.sensor_width = settings.sensor_width
    cam.lens = settings.lens
    cam.shift_x = settings.shift_x
    cam.shift_y = settings.shift_y
    # Blender's render size is per scene; each camera remembers its own image size for export.
    cam["yonosplat_width"] = settings.width
    cam["yonosplat_height"] = settings.height


def _view_image(outcome, view: int, view_name: str):
    """The view's image as a Blender image: the file itself, or a packed copy of a video frame."""
    path = outcome.image_paths[view] if view < len(outcome.image_paths) else None
    if path:
        return bpy.data.images.load(path, check_existing=True)
    if view >= len(outcome.images):
        return None
    array = outcome.images[view]
    height, width = array.shape[:2]
    image = bpy.data.images.new(view_name, width, height, alpha=False)
    rgba = np.ones((height, width, 4), dtype=np.float32)
    rgba[..., :3] = array[::-1].astype(np.float32) / 255.0  # Blender images start at the bottom row
    image.pixels.foreach_set(rgba.ravel())
    image.pack()
    return image
