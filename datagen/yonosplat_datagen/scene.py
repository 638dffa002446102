"""Procedural scenes (bpy): box rooms with furniture-like primitives, and object groups
on a ground plane under a studio photograph sky. Everything is drawn from one numpy
Generator, so a seed fixes the scene and its camera path.
"""

from __future__ import annotations

from dataclasses import dataclass

import bpy
import numpy as np

from . import camera_paths
from .materials import random_colour, random_material, studio_photographs

PRIMITIVES = ("cube", "uv_sphere", "ico_sphere", "cylinder", "cone", "torus", "monkey")


@dataclass
class SceneSpec:
    """What was built: the kind of scene and path, and the cameras to render."""

    kind: str  # "room" or "objects"
    path: str  # "walkthrough" or "orbit"
    c2w: np.ndarray  # (F, 4, 4) OpenCV camera-to-world
    K: np.ndarray  # (3, 3) pixels
    width: int
    height: int


def clear_scene() -> None:
    """Start from an empty file: no objects, materials, images or worlds from before."""
    bpy.ops.wm.read_factory_settings(use_empty=True)


def _add_primitive(kind: str, rng: np.random.Generator):
    ops = bpy.ops.mesh
    if kind == "cube":
        ops.primitive_cube_add(size=1.0)
    elif kind == "uv_sphere":
        ops.primitive_uv_sphere_add(radius=0.5, segments=24, ring_count=12)
    elif kind == "ico_sphere":
        ops.primitive_ico_sphere_add(radius=0.5, subdivisions=int(rng.integers(1, 3)))
    elif kind == "cylinder":
        ops.primitive_cylinder_add(radius=0.5, depth=1.0, vertices=24)
    elif kind == "cone":
        ops.primitive_cone_add(radius1=0.5, depth=1.0, vertices=24)
    elif kind == "torus":
        ops.primitive_torus_add(major_radius=0.4, minor_radius=rng.uniform(0.08, 0.18))
    elif kind == "monkey":
        ops.primitive_monkey_add(size=1.0)
    obj = bpy.context.active_object
    if kind in ("uv_sphere", "ico_sphere", "cylinder", "cone", "torus", "monkey"):
        for poly in obj.data.polygons:
            poly.use_smooth = True
    return obj


def _box_face(name: str, corners: list[tuple[float, float, float]], material) -> None:
    """One quad of a room, built with its real size so object-space textures are in metres."""
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(corners, [], [(0, 1, 2, 3)])
    obj = bpy.data.objects.new(name, mesh)
    obj.data.materials.append(material)
    bpy.context.scene.collection.objects.link(obj)


def _room(rng: np.random.Generator, photos: list[str]) -> tuple[np.ndarray, np.ndarray, bool]:
    """A box interior; returns (inner min corner, inner max corner, has ceiling)."""
    half = np.array([rng.uniform(2.0, 4.5), rng.uniform(2.0, 4.5)])
    height = rng.uniform(2.4, 3.6)
    x0, y0, x1, y1 = -half[0], -half[1], half[0], half[1]
    wall_mat = random_material(rng, "walls", photos)
    # Quads wound so their normals face into the room.
    _box_face("floor", [(x0, y0, 0), (x1, y0, 0), (x1, y1, 0), (x0, y1, 0)], random_material(rng, "floor", photos))
    has_ceiling = rng.random() < 0.8  # an open roof lets the sky photograph light the room
    if has_ceiling:
        _box_face("ceiling", [(x0, y0, height), (x0, y1, height), (x1, y1, height), (x1, y0, height)],
                  random_material(rng, "ceiling", photos))
    walls = [
        [(x0, y0, 0), (x0, y0, height), (x1, y0, height), (x1, y0, 0)],
        [(x1, y0, 0), (x1, y0, height), (x1, y1, height), (x1, y1, 0)],
        [(x1, y1, 0), (x1, y1, height), (x0, y1, height), (x0, y1, 0)],
        [(x0, y1, 0), (x0, y1, height), (x0, y0, height), (x0, y0, 0)],
    ]
    for i, corners in enumerate(walls):
        # Walls share a material most of the time, as painted rooms do.
        mat = wall_mat if rng.random() < 0.6 else random_material(rng, f"wall{i}", photos)
        _box_face(f"wall{i}", corners, mat)
    return np.array([x0, y0, 0.0]), np.array([x1, y1, height]), has_ceiling


def _scatter_objects(rng, count, region_min, region_max, keep_clear: np.ndarray | None, photos, on_floor_z=None):
    """Random primitives inside a box region, kept at least 0.7 m from ``keep_clear`` points."""
    placed = 0
    for attempt in range(count * 20):
        if placed == count:
            break
        size = rng.uniform(0.25, 1.2)
        xy = region_min[:2] + rng.random(2) * (region_max - region_min)[:2]
        if keep_clear is not None and np.min(np.linalg.norm(keep_clear[:, :2] - xy, axis=1)) < 0.7 + size / 2:
            continue
        kind = str(rng.choice(PRIMITIVES))
        obj = _add_primitive(kind, rng)
        stretch = rng.uniform(0.6, 1.6, 3)
        obj.scale = tuple(size * stretch)
        if on_floor_z is not None and rng.random() < 0.75:
            z = on_floor_z + size * stretch[2] / 2  # standing on the floor
            obj.rotation_euler = (0.0, 0.0, rng.uniform(0, 2 * np.pi))
        else:
            z = rng.uniform(region_min[2] + size / 2, max(region_min[2] + size / 2, region_max[2] - size / 2))
            obj.rotation_euler = tuple(rng.uniform(0, 2 * np.pi, 3))
        obj.location = (xy[0], xy[1], z)
        obj.data.materials.append(random_material(rng, f"{kind}{placed}", photos))
        placed += 1
    return placed


def _world(rng: np.random.Generator, photos: list[str], strength: float) -> None:
    """World lighting: a rotated studio photograph, or a plain sky colour when none ship."""
    world = bpy.data.worlds.new("world")
    bpy.context.scene.world = world
    world.use_nodes = True
    # Cycles' automatic importance map for the sky is slow to build for every scene; a
    # 256-pixel map is quick and lights these 1024x512 photos as well.
    world.cycles.sampling_method = "MANUAL"
    world.cycles.sample_map_resolution = 256
    nodes, links = world.node_tree.nodes, world.node_tree.links
    background = nodes.get("Background") or nodes.new("ShaderNodeBackground")
    background.inputs["Strength"].default_value = strength
    if photos:
        env = nodes.new("ShaderNodeTexEnvironment")
        env.image = bpy.data.images.load(str(rng.choice(photos)), check_existing=True)
        coords, mapping = nodes.new("ShaderNodeTexCoord"), nodes.new("ShaderNodeMapping")
        mapping.inputs["Rotation"].default_value = (0.0, 0.0, rng.uniform(0, 2 * np.pi))
        links.new(coords.outputs["Generated"], mapping.inputs["Vector"])
        links.new(mapping.outputs["Vector"], env.inputs["Vector"])
        links.new(env.outputs["Color"], background.inputs["Color"])
    else:
        background.inputs["Color"].default_value = random_colour(rng)


def _lamp(kind: str, location, energy: float, rng: np.random.Generator, size: float = 0.5) -> None:
    light = bpy.data.lights.new(f"{kind.lower()}_light", kind)
    light.energy = energy
    light.color = tuple(np.clip(1 - rng.uniform(0, 0.25, 3), 0, 1))  # warm or cool white
    if kind in ("POINT", "SPOT"):
        light.shadow_soft_size = size
    elif kind == "AREA":
        light.size = size
    obj = bpy.data.objects.new(light.name, light)
    obj.location = tuple(location)
    if kind in ("SUN", "AREA", "SPOT"):
        obj.rotation_euler = (rng.uniform(0, 0.7), rng.uniform(-0.7, 0.7), rng.uniform(0, 2 * np.pi))
    bpy.context.scene.collection.objects.link(obj)


def build_room_scene(rng, n_frames, width, height, photos) -> SceneSpec:
    room_min, room_max, has_ceiling = _room(rng, photos)
    if rng.random() < 0.7:
        path = "walkthrough"
        c2w = camera_paths.walkthrough(rng, room_min, room_max, n_frames)
    else:
        path = "orbit"
        extent = float(np.min(room_max[:2] - room_min[:2]) / 2)
        centre = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(0.5, 1.2)])
        c2w = camera_paths.orbit(rng, centre, rng.uniform(0.45, 0.8) * extent, n_frames,
                                 min_height=0.4, max_height=room_max[2] - 0.3)
    # Furniture stays clear of the camera path so no frame starts inside an object.
    _scatter_objects(rng, int(rng.integers(4, 12)), room_min + 0.2, room_max - np.array([0.2, 0.2, 0.6]),
                     c2w[:, :3, 3], photos, on_floor_z=0.0)
    _world(rng, photos, strength=rng.uniform(0.2, 1.0))
    for _ in range(int(rng.integers(1, 4))):
        where = room_min + rng.uniform(0.15, 0.85, 3) * (room_max - room_min)
        where[2] = room_max[2] - 0.2
        _lamp(str(rng.choice(["POINT", "AREA"])), where, rng.uniform(40, 250), rng, size=rng.uniform(0.2, 1.0))
    return _spec("room", path, c2w, width, height, rng)


def build_objects_scene(rng, n_frames, width, height, photos) -> SceneSpec:
    ground = random_material(rng, "ground", photos)
    s = 30.0
    _box_face("ground", [(-s, -s, 0), (s, -s, 0), (s, s, 0), (-s, s, 0)], ground)
    spread = rng.uniform(0.8, 2.0)
    count = int(rng.integers(3, 9))
    _scatter_objects(rng, count, np.array([-spread, -spread, 0.0]), np.array([spread, spread, 1.5]),
                     None, photos, on_floor_z=0.0)
    centre = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.3, 0.8)])
    c2w = camera_paths.orbit(rng, centre, spread * rng.uniform(1.8, 3.2), n_frames, min_height=0.3)
    _world(rng, photos, strength=rng.uniform(0.6, 1.6))
    if rng.random() < 0.6:
        _lamp("SUN", (0, 0, 10), rng.uniform(1.0, 4.0), rng)
    return _spec("objects", "orbit", c2w, width, height, rng)


def _spec(kind, path, c2w, width, height, rng) -> SceneSpec:
    fov = rng.uniform(50, 80)  # horizontal field of view, degrees
    return SceneSpec(kind, path, c2w, camera_paths.intrinsics_for_fov(width, height, fov), width, height)


def build_random_scene(rng: np.random.Generator, n_frames: int, width: int, height: int) -> SceneSpec:
    """Clear the file and build a room (60%) or an object group (40%)."""
    clear_scene()
    photos = studio_photographs()
    if rng.random() < 0.6:
        spec = build_room_scene(rng, n_frames, width, height, photos)
    else:
        spec = build_objects_scene(rng, n_frames, width, height, photos)
    bpy.context.scene.view_settings.exposure = rng.uniform(-0.3, 0.4)  # cameras expose differently
    return spec
