"""The Blender side of tests/test_splats.py: scenarios that build splat objects in bpy.

Each runs as ``python splat_scenarios.py NAME FOLDER`` in the Python of one Blender
release (tests/conftest.py's ``blender_python``) and saves what it made to FOLDER; the
assertions live in test_splats.py. Only bpy and numpy are used here: the Blender
environments have nothing else.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
WIDTH, HEIGHT = 64, 48
FIDELITY_SIZES = (0.03, 0.25)  # standard deviations: 1.5 to 12 px at the camera's distance


def random_gaussians(count: int, seed: int, sh_bands: int = 1, spread=(1.2, 0.9, 1.0), sizes=(0.02, 0.12)) -> dict:
    rng = np.random.default_rng(seed)
    quats = rng.normal(size=(count, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    return {
        "means": (rng.uniform(-1, 1, (count, 3)) * spread).astype(np.float32),
        "scales": rng.uniform(*sizes, (count, 3)).astype(np.float32),
        "rotations": quats.astype(np.float32),
        "opacities": rng.uniform(0.3, 1.0, count).astype(np.float32),
        "sh": (rng.normal(size=(count, sh_bands, 3)) * np.r_[0.8, np.full(sh_bands - 1, 0.3)][:, None]
               ).astype(np.float32),
    }


# --------------------------------------------------------------------------------------
# Scenarios that run inside Blender (child process).

def _import_splats_alone():
    """Make `yonosplat_addon.splats` importable without running the add-on's own
    __init__ (panel, operators, registration), which these tests do not exercise."""
    import types

    package = types.ModuleType("yonosplat_addon")
    package.__path__ = [str(REPO / "yonosplat_addon")]
    sys.modules.setdefault("yonosplat_addon", package)


def _blender_setup():
    sys.path.insert(0, str(REPO / "backend"))
    _import_splats_alone()
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy


def _save(folder: Path, name: str, **arrays):
    np.savez(folder / f"{name}.npz", **arrays)


def scenario_round_trip(folder: Path):
    bpy = _blender_setup()
    import bmesh

    from yonosplat.core import GaussianScene
    from yonosplat_addon.splats import build_splat_object, splat_object_to_scene

    data = random_gaussians(200, seed=1, sh_bands=4)
    obj = build_splat_object("round trip", bpy.context.scene.collection, GaussianScene(**data))
    _save(folder, "identity", **splat_object_to_scene(obj).arrays())

    # Delete vertex 5 the way a user does: in edit mode, and export while still there.
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    edit = bmesh.from_edit_mesh(obj.data)
    edit.verts.ensure_lookup_table()
    for vertex in edit.verts:
        vertex.select = vertex.index == 5
    bmesh.update_edit_mesh(obj.data)
    bpy.ops.mesh.delete(type="VERT")
    _save(folder, "deleted", **splat_object_to_scene(obj).arrays())
    bpy.ops.object.mode_set(mode="OBJECT")

    similarity = (np.diag([1.7, 1.7, 1.7, 1.0]) @ _rotation_4x4(0.4, (0.3, -0.5, 0.8)))
    similarity[:3, 3] = (0.5, -2.0, 1.25)
    obj.matrix_world = _matrix(similarity)
    _save(folder, "similarity", matrix=np.array(obj.matrix_world), **splat_object_to_scene(obj).arrays())

    sheared = np.array([[1.5, 0.4, 0.0, 1.0], [0.0, 0.7, 0.2, 0.0], [0.3, 0.0, -1.1, 2.0], [0, 0, 0, 1.0]])
    obj.matrix_world = _matrix(sheared)
    _save(folder, "sheared", matrix=np.array(obj.matrix_world), **splat_object_to_scene(obj).arrays())

    # Repeated eigenvalues (spheres, discs) and a mirror: the hard cases of re-decomposition.
    degenerate = degenerate_gaussians()
    other = build_splat_object("degenerate", bpy.context.scene.collection, GaussianScene(**degenerate))
    mirrored = np.diag([-1.0, 1.0, 1.0, 1.0])
    other.matrix_world = _matrix(mirrored)
    _save(folder, "mirrored", matrix=mirrored, **splat_object_to_scene(other).arrays())
    stretched = np.diag([2.0, 1.0, 1.0, 1.0])
    other.matrix_world = _matrix(stretched)
    _save(folder, "stretched", matrix=stretched, **splat_object_to_scene(other).arrays())


def degenerate_gaussians():
    data = random_gaussians(60, seed=5)
    data["scales"][:20] = 0.05  # spheres
    data["scales"][20:40, 1] = data["scales"][20:40, 0]  # two equal axes
    data["scales"][40:, 2] = 0.0  # flat
    return data


def _matrix(array):
    """numpy (rows) -> mathutils.Matrix. A plain nested list assigned to matrix_world is
    read column by column, which silently transposes it."""
    import mathutils

    return mathutils.Matrix(np.asarray(array).tolist())


def _rotation_4x4(angle, axis):
    """Rodrigues' formula (numpy only: the Blender environments have no scipy)."""
    x, y, z = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    cross = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    matrix = np.eye(4)
    matrix[:3, :3] = np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross
    return matrix


def _add_camera(bpy, scene, name="camera"):
    """A camera at (0.3, -0.2, 4.5), slightly turned, with an off-centre principal point."""
    data = bpy.data.cameras.new(name)
    data.lens, data.sensor_width, data.sensor_fit = 30.0, 36.0, "HORIZONTAL"
    data.shift_x, data.shift_y = 0.06, -0.04
    camera = bpy.data.objects.new(name, data)
    matrix = _rotation_4x4(0.15, (1.0, 0.5, 0.0))
    matrix[:3, 3] = (0.3, -0.2, 4.5)
    camera.matrix_world = _matrix(matrix)
    scene.collection.objects.link(camera)
    scene.camera = camera
    return camera


def scenario_instances(folder: Path):
    bpy = _blender_setup()
    from yonosplat.core import GaussianScene
    from yonosplat_addon.splats import build_splat_object
    from yonosplat_addon.splats.inputs import get_input, set_input

    scene = bpy.context.scene
    _add_camera(bpy, scene)
    data = random_gaussians(2000, seed=2)
    data["means"][:7] = (0.0, 0.0, 9.0)  # behind the camera (z = 4.5 looking down -z): culled
    obj = build_splat_object("instances", scene.collection, GaussianScene(**data), preview_density=0.25)
    modifier = obj.modifiers[0]
    counts = {"density_input": get_input(modifier, "Preview Density"), "resolution_x_input": None}

    def evaluate(key):
        depsgraph = bpy.context.evaluated_depsgraph_get()
        geometry = obj.evaluated_get(depsgraph).evaluated_geometry()
        instances = geometry.instances_pointcloud()
        counts[key] = len(instances.points) if instances is not None else 0
        counts[key + "_realised_vertices"] = len(geometry.mesh.vertices) if geometry.mesh else 0

    evaluate("viewport_default")  # the depsgraph Python gets is the viewport one: Is Viewport is true
    set_input(modifier, "Preview Density", 1.0)
    obj.update_tag()
    evaluate("viewport_full")
    scene.render.resolution_x, scene.render.resolution_percentage = 640, 50
    bpy.context.view_layer.update()
    counts["resolution_x_input"] = get_input(obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).modifiers[0],
                                             "Resolution X")
    # Renders draw every splat whatever the preview density, unless Preview In Render is on.
    from yonosplat_addon.splats import apply_splat_render_settings

    scene.render.engine = "CYCLES"
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 32, 24, 100
    apply_splat_render_settings(scene)
    set_input(modifier, "Preview Density", 0.0)
    obj.update_tag()
    evaluate("viewport_none")
    for preview_in_render in (False, True):
        set_input(modifier, "Preview In Render", preview_in_render)
        scene.render.filepath = str(folder / f"render_preview_{preview_in_render}.png")
        bpy.ops.render.render(write_still=True)
    (folder / "counts.json").write_text(json.dumps(counts))

    # Without a scene camera the splats fall back to flat ellipses across their two largest axes.
    scene.camera = None
    set_input(modifier, "Preview Density", 1.0)
    obj.update_tag()
    depsgraph = bpy.context.evaluated_depsgraph_get()
    geometry = obj.evaluated_get(depsgraph).evaluated_geometry()  # keep it alive while reading
    instances = geometry.instances_pointcloud()
    transforms = instances.attributes["instance_transform"]
    flat = np.empty(len(transforms.data) * 16, dtype=np.float32)
    transforms.data.foreach_get("value", flat)
    _save(folder, "oriented", transforms=flat.reshape(-1, 4, 4))


def scenario_fidelity(folder: Path, samples: int | None = None):
    bpy = _blender_setup()
    from yonosplat.core import GaussianScene
    from yonosplat_addon.splats import apply_splat_render_settings, build_splat_object

    scene = bpy.context.scene
    camera = _add_camera(bpy, scene)
    data = random_gaussians(300, seed=3, sh_bands=16, sizes=FIDELITY_SIZES)  # SH degree 3
    # Built with the default preview density: the render must still draw every splat.
    obj = build_splat_object("fidelity", scene.collection, GaussianScene(**data))
    placement = _rotation_4x4(0.3, (0.0, 0.0, 1.0))
    placement[:3, 3] = (0.1, 0.05, -0.3)
    obj.matrix_world = _matrix(placement)
    scene.render.engine = "CYCLES"
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = WIDTH, HEIGHT, 100
    if samples is None:
        apply_splat_render_settings(scene)  # the defaults: one sample at each pixel centre
    else:
        apply_splat_render_settings(scene, samples=samples)
    scene.render.filepath = str(folder / "cycles.png")
    bpy.ops.render.render(write_still=True)
    cam = camera.data
    _save(folder, "scene", placement=placement, camera_to_world=np.array(camera.matrix_world),
          lens=cam.lens, sensor_width=cam.sensor_width, shift=np.array([cam.shift_x, cam.shift_y]), **data)


def scenario_bad_input(folder: Path):
    bpy = _blender_setup()
    from yonosplat.core import GaussianScene
    from yonosplat_addon.splats import build_splat_object, splat_object_to_scene

    good = random_gaussians(4, seed=4)
    cases = {
        "scales_shape": dict(good, scales=np.zeros((4, 2))),
        "opacity_logits": dict(good, opacities=np.full(4, 3.0)),
        "log_scales": dict(good, scales=np.full((4, 3), -4.0)),
        "plain_colours": dict(good, sh=np.full((4, 3), 0.5)),
        "nan_means": dict(good, means=np.full((4, 3), np.nan)),
        "empty": {key: value[:0] for key, value in good.items()},
    }
    before = (len(bpy.data.objects), len(bpy.data.meshes))
    messages = {}
    for name, arrays in cases.items():
        try:
            build_splat_object("bad", bpy.context.scene.collection, GaussianScene(**arrays))
            messages[name] = None
        except ValueError as error:
            messages[name] = str(error)
    messages["unchanged"] = before == (len(bpy.data.objects), len(bpy.data.meshes))
    plain = bpy.data.objects.new("plain mesh", bpy.data.meshes.new("plain mesh"))
    try:
        splat_object_to_scene(plain)
        messages["not_splats"] = None
    except ValueError as error:
        messages["not_splats"] = str(error)
    (folder / "messages.json").write_text(json.dumps(messages))


SCENARIOS = {"round_trip": scenario_round_trip, "instances": scenario_instances, "fidelity": scenario_fidelity,
             "bad_input": scenario_bad_input}

if __name__ == "__main__":
    SCENARIOS[sys.argv[1]](Path(sys.argv[2]))
