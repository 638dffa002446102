"""Render the bundled demo images: one static, textured scene seen from a moving camera.

    .venv/bin/python tools/make_sample_images.py            # writes backend/yonosplat/assets/samples/scene/

Run once; its outputs are committed. Uses bpy as a module (Cycles on the CPU, few samples,
small images) and a studio HDRI shipped inside the bpy wheel for light and background, so
nothing is downloaded. Writes six JPEGs plus transforms.json with the true cameras in the
nerfstudio convention (OpenGL camera-to-world, pixel fl_x fl_y cx cy w h).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
import tempfile
from pathlib import Path

import bpy
import numpy as np
from mathutils import Vector
from PIL import Image

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "backend"))
from yonosplat.io.atomic import atomic_write  # noqa: E402

DEFAULT_OUT = ROOT / "backend" / "yonosplat" / "assets" / "samples" / "scene"
WIDTH, HEIGHT = 320, 240
LENS_MM, SENSOR_MM = 28.0, 36.0  # horizontal sensor fit: fx = lens / sensor * width
VIEWS = 6


def new_material(name: str, build) -> bpy.types.Material:
    """A Principled BSDF material whose base colour comes from ``build(nodes, links)``."""
    material = bpy.data.materials.new(name)
    material.use_nodes = True
    nodes, links = material.node_tree.nodes, material.node_tree.links
    bsdf = nodes["Principled BSDF"]
    bsdf.inputs["Roughness"].default_value = 0.6
    # Object coordinates: texture size in metres, the same on every face.
    coordinates = nodes.new("ShaderNodeTexCoord").outputs["Object"]
    links.new(build(nodes, links, coordinates), bsdf.inputs["Base Color"])
    return material


def checker(scale: float, a, b):
    def build(nodes, links, coordinates):
        node = nodes.new("ShaderNodeTexChecker")
        links.new(coordinates, node.inputs["Vector"])
        node.inputs["Scale"].default_value = scale
        node.inputs["Color1"].default_value = (*a, 1.0)
        node.inputs["Color2"].default_value = (*b, 1.0)
        return node.outputs["Color"]

    return build


def voronoi_cells(scale: float):
    """Cells of random colours (a 3D texture, so every face of a box is covered)."""

    def build(nodes, links, coordinates):
        node = nodes.new("ShaderNodeTexVoronoi")
        links.new(coordinates, node.inputs["Vector"])
        node.inputs["Scale"].default_value = scale
        darken = nodes.new("ShaderNodeMixRGB")
        darken.blend_type = "MULTIPLY"
        darken.inputs["Fac"].default_value = 0.5
        darken.inputs["Color2"].default_value = (0.6, 0.35, 0.25, 1.0)
        links.new(node.outputs["Color"], darken.inputs["Color1"])
        return darken.outputs["Color"]

    return build


def noise_ramp(scale: float, a, b):
    def build(nodes, links, coordinates):
        noise = nodes.new("ShaderNodeTexNoise")
        links.new(coordinates, noise.inputs["Vector"])
        noise.inputs["Scale"].default_value = scale
        noise.inputs["Detail"].default_value = 6.0
        ramp = nodes.new("ShaderNodeValToRGB")
        ramp.color_ramp.elements[0].color = (*a, 1.0)
        ramp.color_ramp.elements[1].color = (*b, 1.0)
        links.new(noise.outputs["Fac"], ramp.inputs["Fac"])
        return ramp.outputs["Color"]

    return build


def build_scene() -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene

    bpy.ops.mesh.primitive_plane_add(size=12.0)
    bpy.context.object.data.materials.append(
        new_material("floor", checker(2.5, (0.55, 0.5, 0.42), (0.2, 0.17, 0.15)))
    )
    bpy.ops.mesh.primitive_cube_add(size=1.2, location=(-0.9, 0.3, 0.6), rotation=(0, 0, 0.4))
    bpy.context.object.data.materials.append(new_material("cells", voronoi_cells(4.0)))
    bpy.ops.mesh.primitive_uv_sphere_add(radius=0.6, location=(0.8, -0.2, 0.6), segments=48, ring_count=24)
    bpy.ops.object.shade_smooth()
    bpy.context.object.data.materials.append(new_material("marble", noise_ramp(3.0, (0.05, 0.15, 0.45), (0.85, 0.8, 0.6))))
    bpy.ops.mesh.primitive_cylinder_add(radius=0.35, depth=1.6, location=(0.2, 1.3, 0.8))
    bpy.context.object.data.materials.append(new_material("tiles", checker(5.0, (0.08, 0.4, 0.15), (0.8, 0.65, 0.1))))
    bpy.ops.mesh.primitive_monkey_add(size=0.8, location=(0.1, -1.2, 0.45), rotation=(0, 0, -0.5))
    bpy.ops.object.shade_smooth()
    bpy.context.object.data.materials.append(new_material("wood", noise_ramp(6.0, (0.25, 0.12, 0.05), (0.75, 0.5, 0.25))))

    world = bpy.data.worlds.new("studio")
    world.use_nodes = True
    environment = world.node_tree.nodes.new("ShaderNodeTexEnvironment")
    hdri = Path(bpy.utils.system_resource("DATAFILES", path="studiolights/world")) / "courtyard.exr"
    environment.image = bpy.data.images.load(str(hdri))
    world.node_tree.links.new(environment.outputs["Color"], world.node_tree.nodes["Background"].inputs["Color"])
    scene.world = world

    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 24
    scene.cycles.use_denoising = True
    scene.render.resolution_x, scene.render.resolution_y = WIDTH, HEIGHT
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.view_settings.view_transform = "Standard"  # photo-like contrast, not AgX's flat look
    scene.view_settings.exposure = -1.3  # the courtyard HDRI is bright: keep the highlights


def camera_positions() -> list[Vector]:
    """An arc in front of the objects at eye height: a short, smooth camera path."""
    positions = []
    for i in range(VIEWS):
        angle = math.radians(-35.0 + 70.0 * i / (VIEWS - 1))
        positions.append(Vector((4.6 * math.sin(angle), -4.6 * math.cos(angle), 1.9 + 0.15 * math.sin(2 * angle))))
    return positions


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder (default: %(default)s)")
    parser.add_argument("--quality", type=int, default=92, help="JPEG quality (default: %(default)s)")
    args = parser.parse_args()

    build_scene()
    scene = bpy.context.scene
    camera_data = bpy.data.cameras.new("camera")
    camera_data.lens, camera_data.sensor_width, camera_data.sensor_fit = LENS_MM, SENSOR_MM, "HORIZONTAL"
    camera = bpy.data.objects.new("camera", camera_data)
    scene.collection.objects.link(camera)
    scene.camera = camera
    target = Vector((0.0, 0.1, 0.55))

    frames = []
    with tempfile.TemporaryDirectory() as scratch:
        for i, position in enumerate(camera_positions()):
            camera.location = position
            camera.rotation_euler = (target - position).to_track_quat("-Z", "Y").to_euler()
            bpy.context.view_layer.update()
            rendered = Path(scratch) / f"view_{i:02d}.png"
            scene.render.filepath = str(rendered)
            bpy.ops.render.render(write_still=True)

            name = f"view_{i:02d}.jpg"
            buffer = io.BytesIO()
            Image.open(rendered).convert("RGB").save(buffer, format="JPEG", quality=args.quality, optimize=True)
            with atomic_write(args.out / name, "wb") as handle:
                handle.write(buffer.getvalue())
            # Blender cameras look down -Z with +Y up: matrix_world is already OpenGL c2w.
            c2w = np.array(camera.matrix_world, dtype=np.float64)
            frames.append({"file_path": name, "transform_matrix": c2w.round(6).tolist()})
            print(f"rendered {name}: {len(buffer.getvalue()) / 1000:.1f} kB", flush=True)

    focal = LENS_MM / SENSOR_MM * WIDTH
    transforms = {
        "camera_model": "OPENCV",
        "fl_x": focal,
        "fl_y": focal,
        "cx": WIDTH / 2,
        "cy": HEIGHT / 2,
        "w": WIDTH,
        "h": HEIGHT,
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "frames": frames,
        "comment": "Rendered by tools/make_sample_images.py (Blender Cycles); true cameras, OpenGL c2w.",
    }
    with atomic_write(args.out / "transforms.json", "w") as handle:
        json.dump(transforms, handle, indent=2)
    print(f"wrote {len(frames)} views and transforms.json to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
