"""Cycles set-up and frame rendering (bpy).

Speed choices, measured in benchmarks/results/datagen_speed.json: few samples (default
4) with OpenImageDenoise on, which removes the noise such low sample counts leave
(4 denoised samples look like 16; 1 is visibly blurred); fast GI; at most 4 light
bounces; persistent data so that only the camera changes between frames
of one scene (the scene's BVH is built once). Cycles runs on a GPU when Blender finds
one (OptiX, CUDA, HIP, oneAPI or Metal) and falls back to the CPU otherwise.
"""

from __future__ import annotations

import os

import bpy
import numpy as np
from yonosplat.core.geometry import (  # opencv_to_opengl: OpenCV camera axes -> Blender's (y up, looking down -z)
    BLENDER_SENSOR_WIDTH_MM, opencv_to_opengl, pinhole_to_blender_lens)

GPU_BACKENDS = ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL")


def enable_gpu() -> str:
    """Turn on the first GPU backend with a device; returns its name, or "CPU"."""
    try:
        prefs = bpy.context.preferences.addons["cycles"].preferences
    except KeyError:
        return "CPU"
    for backend in GPU_BACKENDS:
        try:
            prefs.compute_device_type = backend
        except TypeError:  # this build has no such backend
            continue
        devices = prefs.get_devices_for_type(backend)
        if any(device.type != "CPU" for device in devices):
            for device in devices:
                device.use = device.type != "CPU"
            return backend
    prefs.compute_device_type = "NONE"
    return "CPU"


def denoiser_available() -> bool:
    """OpenImageDenoise ships with the bpy wheel on x86-64; check instead of assuming."""
    return bool(getattr(bpy.app.build_options, "openimagedenoise", True))


def configure_cycles(width: int, height: int, samples: int, denoise: bool, device: str, seed: int) -> None:
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    cycles = scene.cycles
    cycles.device = "CPU" if device == "CPU" else "GPU"
    cycles.samples = samples
    cycles.use_adaptive_sampling = False  # equal work per pixel: reproducible timing
    cycles.seed = seed
    cycles.use_denoising = denoise and denoiser_available()
    if cycles.use_denoising:
        cycles.denoiser = "OPENIMAGEDENOISE"
        cycles.denoising_input_passes = "RGB_ALBEDO_NORMAL"
        cycles.denoising_prefilter = "FAST"
    # Fast GI ends light paths after one bounce with an ambient-occlusion estimate: in the
    # closed rooms it halved the CPU time per frame (2.3 -> 1.2 CPU-s at 224x224, 4
    # samples) with a barely visible change in brightness.
    cycles.use_fast_gi = True
    cycles.ao_bounces_render = 1
    cycles.max_bounces = 4
    cycles.diffuse_bounces = 2
    cycles.glossy_bounces = 2
    cycles.transmission_bounces = 2
    cycles.transparent_max_bounces = 2
    cycles.caustics_reflective = False
    cycles.caustics_refractive = False
    # Fireflies survive the denoiser as white dots at these sample counts: clamp and blur
    # glossy paths (a little bias is better than sparkles the network would try to fit).
    cycles.sample_clamp_direct = 8.0
    cycles.sample_clamp_indirect = 3.0
    cycles.blur_glossy = 1.0
    scene.render.use_persistent_data = True
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = False
    # Images as a camera would store them: sRGB display values, no filmic look.
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGB"
    scene.render.image_settings.color_depth = "8"
    scene.render.image_settings.compression = 15  # fast to write, PNGs are small anyway


def add_render_camera(K: np.ndarray, width: int, height: int) -> bpy.types.Object:
    """The scene's camera, whose projection equals the pixel intrinsics K (square pixels)."""
    cam_data = bpy.data.cameras.new("camera")
    cam_data.sensor_fit = "HORIZONTAL"
    cam_data.sensor_width = BLENDER_SENSOR_WIDTH_MM
    cam_data.lens, cam_data.shift_x, cam_data.shift_y = pinhole_to_blender_lens(K, width, height)
    cam_data.clip_start, cam_data.clip_end = 0.05, 200.0
    cam = bpy.data.objects.new("camera", cam_data)
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.scene.camera = cam
    return cam


def set_camera_pose(cam: bpy.types.Object, c2w_opencv: np.ndarray) -> None:
    from mathutils import Matrix

    cam.matrix_world = Matrix(opencv_to_opengl(np.asarray(c2w_opencv, dtype=np.float64)).tolist())


def render_frame(path: str) -> None:
    bpy.context.scene.render.filepath = os.path.abspath(path)
    bpy.ops.render.render(write_still=True)


DEPTH_FILE_PREFIX = "depth_pass_"


def enable_depth_output(directory: str) -> bool:
    """Make every render also write Cycles' depth pass into ``directory`` as a 32-bit float
    EXR, through a compositor File Output node (the render result's pixels cannot be read
    in background mode). The depth pass is z along the camera axis in scene units, the
    convention of our depth maps. False on Blender versions before 5.0, whose compositor
    API differs: their scenes are written without depth."""
    scene = bpy.context.scene
    if not hasattr(scene, "compositing_node_group"):
        return False
    bpy.context.view_layer.use_pass_z = True
    tree = bpy.data.node_groups.new("yonosplat depth output", "CompositorNodeTree")
    scene.compositing_node_group = tree
    layers = tree.nodes.new("CompositorNodeRLayers")
    output = tree.nodes.new("CompositorNodeOutputFile")
    output.directory = os.path.abspath(directory)
    output.file_name = DEPTH_FILE_PREFIX
    output.format.media_type = "IMAGE"
    output.format.file_format = "OPEN_EXR"
    output.format.color_depth = "32"
    output.file_output_items.new("FLOAT", "z")
    tree.links.new(layers.outputs["Depth"], output.inputs[0])
    return True


def take_depth(directory: str) -> np.ndarray:
    """The depth pass the last render wrote into ``directory`` -> float32 (H, W), top row
    first, 0 where no surface was hit; the EXR is deleted."""
    names = [n for n in os.listdir(directory) if n.startswith(DEPTH_FILE_PREFIX) and n.endswith(".exr")]
    if len(names) != 1:
        raise RuntimeError(f"expected one depth pass file in {directory}, found {sorted(names)}")
    path = os.path.join(directory, names[0])
    image = bpy.data.images.load(path, check_existing=False)
    try:
        width, height = image.size
        pixels = np.empty(width * height * image.channels, dtype=np.float32)
        image.pixels.foreach_get(pixels)
        depth = pixels.reshape(height, width, image.channels)[::-1, :, 0]  # Blender's rows run bottom-up
    finally:
        bpy.data.images.remove(image)
    os.remove(path)
    return np.where(np.isfinite(depth) & (depth > 0) & (depth < 1e6), depth, 0.0).astype(np.float32)
