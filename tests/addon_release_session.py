"""The Blender side of tests/test_addon_releases.py: the installed extension, as a user
of one Blender release has it.

``python addon_release_session.py OUT ZIP WORKER_PYTHON`` runs in the Python of one
release (only bpy and numpy there, like a Blender without PyTorch), installs the
extension zip, and reconstructs through the worker backend of WORKER_PYTHON (the
project's .venv). Every scenario records what it saw in OUT/results.json and leaves
files under OUT; the assertions and renders are made on the pytest side.
Inputs prepared by pytest: OUT/images/ (two PNGs), OUT/source.ply (SH degree 3).

Reading it: each ``@scenario("name")`` function returns the record ``name``; they run in
the order they are written, after ``install``, each given the one ``Shared``. A failing
scenario fails its tests with the Blender-side traceback, this file's failing line first.
"""

from __future__ import annotations

import importlib.util
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import numpy as np
from blender_session import ADDON_MODULE, addon, install_zip, run_installed, select_only, use_worker
from scenario_log import Scenarios, error_message

# Object placement for the transform test: a turn about a tilted axis, a move, a uniform scale.
PLACEMENT_ANGLE, PLACEMENT_AXIS, PLACEMENT_SCALE = 1.1, (0.3, -0.4, 0.87), 1.3
PLACEMENT_OFFSET = (0.4, -1.2, 0.7)


def placement_matrix() -> np.ndarray:
    x, y, z = np.asarray(PLACEMENT_AXIS, dtype=np.float64) / np.linalg.norm(PLACEMENT_AXIS)
    cross = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    turn = np.eye(3) + np.sin(PLACEMENT_ANGLE) * cross + (1 - np.cos(PLACEMENT_ANGLE)) * cross @ cross
    matrix = np.eye(4)
    matrix[:3, :3] = PLACEMENT_SCALE * turn
    matrix[:3, 3] = PLACEMENT_OFFSET
    return matrix


def moved_camera(c2w: np.ndarray) -> np.ndarray:
    """The camera ``c2w`` moved with the splats by ``placement_matrix``, its axes kept of unit length."""
    placement = placement_matrix()
    moved = placement @ c2w
    moved[:3, :3] /= np.cbrt(np.linalg.det(placement[:3, :3]))
    return moved


# ====================================================================== helpers (bpy)

def _snapshot():
    import bpy

    kinds = ("objects", "meshes", "pointclouds", "cameras", "images", "collections", "materials", "node_groups")
    return {kind: sorted(i.name for i in getattr(bpy.data, kind)) for kind in kinds}


def _attributes(obj) -> dict:
    """name -> (data type, values as a list) of every point attribute of a point cloud."""
    out = {}
    for attribute in obj.data.attributes:
        if attribute.name.startswith(".") or attribute.domain != "POINT":
            continue
        field = "value" if attribute.data_type in ("FLOAT", "QUATERNION", "INT") else "vector"
        width = {"FLOAT": 1, "INT": 1, "FLOAT_VECTOR": 3, "FLOAT4": 4, "QUATERNION": 4}.get(attribute.data_type)
        if width is None:
            out[attribute.name] = (attribute.data_type, None)
            continue
        values = np.empty(len(attribute.data) * width, dtype=np.float32)
        attribute.data.foreach_get(field, values)
        out[attribute.name] = (attribute.data_type, values.reshape(len(attribute.data), width))
    return out


def _new_objects(before: dict) -> list:
    """The objects made since ``before`` (a _snapshot)."""
    import bpy

    return [o for o in bpy.data.objects if o.name not in before["objects"]]


def _first_new_object(operator, **options):
    """The first object that ``operator(**options)`` adds to the file."""
    before = _snapshot()
    operator(**options)
    return _new_objects(before)[0]


def _place(obj) -> None:
    """Move ``obj`` by placement_matrix() (a turn, a move, a uniform scale)."""
    import bpy
    from mathutils import Matrix

    obj.matrix_world = Matrix(placement_matrix().tolist())
    bpy.context.view_layer.update()


# ====================================================================== the session (bpy)

@dataclass
class Shared:
    """What every scenario after ``install`` is given: the output folder and its inputs, and
    the installed add-on's splats module (the worker backend set in its preferences)."""

    out: Path
    images: Path  # OUT/images: the two PNGs every reconstruction reads
    source: Path  # OUT/source.ply
    splats: ModuleType
    native: bool  # this Blender has native Gaussian splats (5.3 and later)

    @classmethod
    def of_installed_addon(cls, out: Path, worker_python: str) -> Shared:
        splats = addon("splats")
        native = splats.native_splats_available()
        use_worker(worker_python)
        return cls(out=out, images=out / "images", source=out / "source.ply", splats=splats, native=native)

    @property
    def styles(self) -> tuple:
        """The splat styles this Blender can build."""
        return ("GEOMETRY_NODES", "NATIVE") if self.native else ("GEOMETRY_NODES",)


scenario = Scenarios()  # @scenario("name") over f(shared) -> dict: the record "name", in the order written


def session(out: Path, zip_path: str, worker_python: str) -> None:
    """Install the zip, then run every scenario in order into OUT/results.json."""
    run_installed(out, lambda: install(zip_path), scenario,
                  lambda: Shared.of_installed_addon(out, worker_python))


def install(zip_path: str) -> dict:
    """The first record, "install": the others need the installed add-on."""
    import bpy

    return {"result": install_zip(zip_path), "enabled": ADDON_MODULE in bpy.context.preferences.addons,
            "operators": all(hasattr(bpy.ops.yonosplat, op) for op in ("reconstruct", "import_ply", "export_ply")),
            "torch_imported": "torch" in sys.modules, "native_available": addon("splats").native_splats_available()}


# ====================================================================== scenarios (bpy): reconstruct

def reconstruct(shared: Shared, style: str) -> dict:
    """Reconstruct OUT/images in ``style``; the splats' arrays go to OUT/reconstruct_STYLE.npz."""
    import bpy

    before = _snapshot()
    result = bpy.ops.yonosplat.reconstruct(directory=str(shared.images), splat_style=style, z_up=True)
    made = _new_objects(before)
    splat = next((o for o in made if shared.splats.is_splat_object(o)), None)
    arrays = shared.splats.splat_object_to_scene(splat).arrays() if splat else None
    if arrays is not None:
        np.savez(shared.out / f"reconstruct_{style}.npz", **arrays)
    return {"result": sorted(result), "kinds": sorted(o.type for o in made),
            "cameras": sorted(str(o.get("yonosplat_image")) for o in made if o.type == "CAMERA"),
            "gaussians": 0 if arrays is None else len(arrays["means"])}


@scenario("reconstruct_auto")
def reconstruct_auto(shared: Shared) -> dict:
    return reconstruct(shared, "AUTO")


@scenario("reconstruct_geometry_nodes")
def reconstruct_geometry_nodes(shared: Shared) -> dict:
    return reconstruct(shared, "GEOMETRY_NODES")


@scenario("reconstruct_broken_image_changes_nothing")
def reconstruct_broken_image_changes_nothing(shared: Shared) -> dict:
    import bpy

    broken = shared.out / "broken"
    broken.mkdir()
    for path in shared.images.iterdir():
        (broken / path.name).write_bytes(path.read_bytes())
    (broken / "view_9.png").write_bytes(b"this is not a png")
    before = _snapshot()
    message = error_message(bpy.ops.yonosplat.reconstruct, directory=str(broken))
    return {"message": message, "unchanged": _snapshot() == before}


# ====================================================================== scenarios (bpy): PLY in and out

@scenario("import_export")
def import_export(shared: Shared) -> dict:
    """OUT/source.ply imported in two styles, exported as it is and placed:
    OUT/identity_STYLE.ply and OUT/placed_STYLE.ply."""
    import bpy

    record = {}
    for style in ("GEOMETRY_NODES", "AUTO"):
        before = _snapshot()
        record[f"import_{style}"] = sorted(bpy.ops.yonosplat.import_ply(filepath=str(shared.source), splat_style=style))
        obj = _new_objects(before)[0]
        record[f"type_{style}"] = obj.type
        select_only([obj])
        bpy.ops.yonosplat.export_ply(filepath=str(shared.out / f"identity_{style}.ply"))
        _place(obj)
        bpy.ops.yonosplat.export_ply(filepath=str(shared.out / f"placed_{style}.ply"))
    return record


@scenario("native_style_before_5_3_is_a_clear_error")
def native_style_before_5_3_is_a_clear_error(shared: Shared) -> dict:
    import bpy

    if shared.native:
        return {"skipped": "this Blender has native splats"}
    before = _snapshot()
    message = error_message(bpy.ops.yonosplat.import_ply, filepath=str(shared.source), splat_style="NATIVE")
    return {"message": message, "unchanged": _snapshot() == before}


@scenario("native_matches_blender_importer")
def native_matches_blender_importer(shared: Shared) -> dict:
    """Blender's PLY importer beside ours in the native style (attributes and their largest
    differences); Blender's object exported by ours: OUT/blender_identity.ply and _placed.ply."""
    import bpy

    if not shared.native:
        return {"skipped": "no native splats in this Blender"}
    theirs = _first_new_object(bpy.ops.wm.ply_import, filepath=str(shared.source))
    ours = _first_new_object(bpy.ops.yonosplat.import_ply, filepath=str(shared.source), splat_style="NATIVE")
    a, b = _attributes(theirs), _attributes(ours)
    differences = {name: float(np.abs(a[name][1] - b[name][1]).max()) for name in a if name in b
                   and a[name][1] is not None and b[name][1] is not None and a[name][1].shape == b[name][1].shape}
    # Blender's own object, unedited, then moved: both go through our export.
    select_only([theirs])
    bpy.ops.yonosplat.export_ply(filepath=str(shared.out / "blender_identity.ply"))
    _place(theirs)
    bpy.ops.yonosplat.export_ply(filepath=str(shared.out / "blender_placed.ply"))
    return {"theirs": [(n, t) for n, (t, _) in a.items()], "ours": [(n, t) for n, (t, _) in b.items()],
            "differences": differences, "their_type": theirs.data.type, "our_type": ours.data.type}


# ====================================================================== scenarios (bpy): the other formats

def _blender_reads_ours(shared: Shared) -> None:
    """Blender 5.3's own reader of our SPZ, beside its reader of the source PLY: their point
    attributes in OUT/blender_spz.npz and OUT/blender_ply.npz, and each object exported again
    by ours (OUT/blender_spz_exported.ply, OUT/blender_ply_exported.ply)."""
    import bpy

    for label, operator, path in (("blender_spz", bpy.ops.wm.spz_import, shared.out / "exported.spz"),
                                  ("blender_ply", bpy.ops.wm.ply_import, shared.source)):
        theirs = _first_new_object(operator, filepath=str(path))
        attributes = _attributes(theirs)
        np.savez(shared.out / f"{label}.npz", **{name: values for name, (_, values) in attributes.items()})
        select_only([theirs])  # Blender's own splat objects go out through our export too
        bpy.ops.yonosplat.export_ply(filepath=str(shared.out / f"{label}_exported.ply"))


@scenario("formats")
def formats(shared: Shared) -> dict:
    """Every splat format through the add-on's own operators, and Blender 5.3's SPZ importer."""
    import bpy

    record = {}
    for key, extension in (("spz", ".spz"), ("compressed_ply", ".compressed.ply"), ("splat", ".splat")):
        select_only([_first_new_object(bpy.ops.yonosplat.import_ply, filepath=str(shared.source))])
        exported = shared.out / f"exported{extension}"
        getattr(bpy.ops.yonosplat, f"export_{key}")(filepath=str(exported))
        imported = _first_new_object(getattr(bpy.ops.yonosplat, f"import_{key}"), filepath=str(exported))
        record[key] = {"type": imported.type, "size": exported.stat().st_size}
    if shared.native:
        _blender_reads_ours(shared)
    return record


def _web_round_trip(shared: Shared, style: str, key: str, extension: str) -> dict:
    """OUT/source.ply imported in ``style``, placed, exported as ``key`` to OUT/web_STYLE.EXT
    (the error recorded, if any) and imported again."""
    import bpy

    obj = _first_new_object(bpy.ops.yonosplat.import_ply, filepath=str(shared.source), splat_style=style)
    select_only([obj])
    _place(obj)
    exported = shared.out / f"web_{style}{extension}"
    message = error_message(getattr(bpy.ops.yonosplat, f"export_{key}"), filepath=str(exported))
    entry = {"message": message, "written": exported.exists()}
    if message is None:
        operator = getattr(bpy.ops.yonosplat, f"import_{key}")
        entry["type"] = _first_new_object(operator, filepath=str(exported), splat_style=style).type
    return entry


@scenario("web_formats")
def web_formats(shared: Shared) -> dict:
    """SOG and glTF through the add-on's operators, in every splat style this Blender has:
    the moved object exports world space, and the file imports again. SOG needs Pillow
    (the add-on's dependencies); where this Blender has none, its error is recorded."""
    record = {"pillow": importlib.util.find_spec("PIL") is not None}
    for style in shared.styles:
        for key, extension in (("sog", ".sog"), ("gltf", ".glb")):
            record[f"{key}_{style}"] = _web_round_trip(shared, style, key, extension)
    return record


# ====================================================================== scenarios (bpy): cameras, disable

# (lens mm, shift_x, shift_y) of the three probe cameras, each also placed and turned its own way
PROBE_CAMERAS = ((30.0, 0.0, 0.0), (42.0, 0.07, -0.03), (55.0, -0.05, 0.02))


def _probe_cameras() -> list:
    """Three cameras in a new collection, selected alone, each tagged with its image's name."""
    import bpy

    cams = []
    collection = bpy.data.collections.new("probe cameras")
    bpy.context.scene.collection.children.link(collection)
    for i, (lens, shift_x, shift_y) in enumerate(PROBE_CAMERAS):
        data = bpy.data.cameras.new(f"view_{i}.png")
        data.lens, data.shift_x, data.shift_y, data.sensor_fit = lens, shift_x, shift_y, "HORIZONTAL"
        cam = bpy.data.objects.new(f"view_{i}.png", data)
        cam.location, cam.rotation_euler = (0.5 * i, -4.0 + i, 1.0), (1.2 + 0.1 * i, 0.05 * i, 0.3 * i)
        cam["yonosplat_image"] = f"view_{i}.png"
        collection.objects.link(cam)
        cams.append(cam)
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 120, 80, 100
    bpy.context.view_layer.update()
    for cam in bpy.context.view_layer.objects:
        cam.select_set(cam in cams)
    return cams


@scenario("cameras_round_trip")
def cameras_round_trip(shared: Shared) -> dict:
    """The probe cameras exported and imported again in each camera format: how many came
    back, and the largest difference of pose, lens and shift."""
    import bpy

    cams = _probe_cameras()
    report = {}
    for label, fmt, path in (("nerfstudio", "NERFSTUDIO", shared.out / "transforms.json"),
                             ("colmap", "COLMAP", shared.out / "colmap")):
        bpy.ops.yonosplat.export_cameras(filepath=str(path), format=fmt)
        before = _snapshot()
        bpy.ops.yonosplat.import_cameras(filepath=str(path))
        imported = {o["yonosplat_image"]: o for o in _new_objects(before) if o.type == "CAMERA"}
        errors = []
        for cam in cams:
            twin = imported[cam["yonosplat_image"]]
            errors.append(float(np.abs(np.array(twin.matrix_world) - np.array(cam.matrix_world)).max()))
            errors += [abs(getattr(twin.data, a) - getattr(cam.data, a)) for a in ("lens", "shift_x", "shift_y")]
        report[label] = {"count": len(imported), "max_error": max(errors)}
    return report


@scenario("disable")
def disable(shared: Shared) -> dict:
    """A "pip" that would run for a minute, as Install Dependencies starts it: disabling
    the add-on must stop it rather than leave it running behind Blender's back."""
    import bpy

    deps_install = addon("deps_install")
    slow = [sys.executable, "-c", "import time; print('Collecting slow', flush=True); time.sleep(60)"]
    job = deps_install.PipInstall(slow, bootstrap_pip=False).start()
    deadline = time.monotonic() + 30
    while job._process is None and time.monotonic() < deadline:
        time.sleep(0.05)
    bpy.ops.preferences.addon_disable(module=ADDON_MODULE)
    ended = job.wait(30)
    return {"operators_left": hasattr(bpy.types, "YONOSPLAT_OT_reconstruct"), "pip_ended": ended,
            "pip_error": type(job.error).__name__, "pip_exit": job._process.poll()}


if __name__ == "__main__":
    session(Path(sys.argv[1]), sys.argv[2], sys.argv[3])
