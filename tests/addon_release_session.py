"""The Blender side of tests/test_addon_releases.py: the installed extension, as a user
of one Blender release has it.

``python addon_release_session.py OUT ZIP WORKER_PYTHON`` runs in the Python of one
release (only bpy and numpy there, like a Blender without PyTorch), installs the
extension zip, and reconstructs through the worker backend of WORKER_PYTHON (the
project's .venv). Every scenario records what it saw in OUT/results.json and leaves
files under OUT; the assertions and renders are made on the pytest side.
Inputs prepared by pytest: OUT/images/ (two PNGs), OUT/source.ply (SH degree 3).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ADDON_MODULE = "bl_ext.user_default.yonosplat"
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


def session(out: Path, zip_path: str, worker_python: str) -> None:  # noqa: C901 - a list of scenarios
    import bpy
    from mathutils import Matrix

    from scenario_log import ScenarioLog, error_message

    scenario = ScenarioLog(out / "results.json", blender=bpy.app.version_string)
    results = scenario.results

    def select_only(obj):
        for other in bpy.context.view_layer.objects:
            other.select_set(False)
        obj.select_set(True)
        bpy.context.view_layer.objects.active = obj

    def new_objects(before):
        return [o for o in bpy.data.objects if o.name not in before["objects"]]

    @scenario("install")
    def _():
        result = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                                           enable_on_install=True)
        return {"result": sorted(result), "enabled": ADDON_MODULE in bpy.context.preferences.addons,
                "operators": all(hasattr(bpy.ops.yonosplat, op) for op in ("reconstruct", "import_ply", "export_ply")),
                "torch_imported": "torch" in sys.modules, "native_available": _addon("splats").native_splats_available()}

    if not results["install"]["ok"]:
        return
    splats = _addon("splats")
    native = splats.native_splats_available()
    prefs = bpy.context.preferences.addons[ADDON_MODULE].preferences
    prefs.backend_mode = "SUBPROCESS"
    prefs.worker_command = f"{worker_python} -m yonosplat.worker --preset tiny --device cpu"
    images = out / "images"

    def reconstruct(style):
        before = _snapshot()
        result = bpy.ops.yonosplat.reconstruct(directory=str(images), splat_style=style, z_up=True)
        made = new_objects(before)
        splat = next((o for o in made if splats.is_splat_object(o)), None)
        arrays = splats.splat_object_to_scene(splat).arrays() if splat else None
        if arrays is not None:
            np.savez(out / f"reconstruct_{style}.npz", **arrays)
        return {"result": sorted(result), "kinds": sorted(o.type for o in made),
                "cameras": sorted(str(o.get("yonosplat_image")) for o in made if o.type == "CAMERA"),
                "gaussians": 0 if arrays is None else len(arrays["means"])}

    @scenario("reconstruct_auto")
    def _():
        return reconstruct("AUTO")

    @scenario("reconstruct_geometry_nodes")
    def _():
        return reconstruct("GEOMETRY_NODES")

    @scenario("reconstruct_broken_image_changes_nothing")
    def _():
        broken = out / "broken"
        broken.mkdir()
        for path in images.iterdir():
            (broken / path.name).write_bytes(path.read_bytes())
        (broken / "view_9.png").write_bytes(b"this is not a png")
        before = _snapshot()
        message = error_message(bpy.ops.yonosplat.reconstruct, directory=str(broken))
        return {"message": message, "unchanged": _snapshot() == before}

    source = out / "source.ply"

    @scenario("import_export")
    def _():
        record = {}
        for style in ("GEOMETRY_NODES", "AUTO"):
            before = _snapshot()
            record[f"import_{style}"] = sorted(bpy.ops.yonosplat.import_ply(filepath=str(source), splat_style=style))
            obj = new_objects(before)[0]
            record[f"type_{style}"] = obj.type
            select_only(obj)
            bpy.ops.yonosplat.export_ply(filepath=str(out / f"identity_{style}.ply"))
            obj.matrix_world = Matrix(placement_matrix().tolist())
            bpy.context.view_layer.update()
            bpy.ops.yonosplat.export_ply(filepath=str(out / f"placed_{style}.ply"))
        return record

    @scenario("native_style_before_5_3_is_a_clear_error")
    def _():
        if native:
            return {"skipped": "this Blender has native splats"}
        before = _snapshot()
        message = error_message(bpy.ops.yonosplat.import_ply, filepath=str(source), splat_style="NATIVE")
        return {"message": message, "unchanged": _snapshot() == before}

    @scenario("native_matches_blender_importer")
    def _():
        if not native:
            return {"skipped": "no native splats in this Blender"}
        before = _snapshot()
        bpy.ops.wm.ply_import(filepath=str(source))
        theirs = new_objects(before)[0]
        before = _snapshot()
        bpy.ops.yonosplat.import_ply(filepath=str(source), splat_style="NATIVE")
        ours = new_objects(before)[0]
        a, b = _attributes(theirs), _attributes(ours)
        differences = {name: float(np.abs(a[name][1] - b[name][1]).max()) for name in a if name in b
                       and a[name][1] is not None and b[name][1] is not None and a[name][1].shape == b[name][1].shape}
        # Blender's own object, unedited, then moved: both go through our export.
        select_only(theirs)
        bpy.ops.yonosplat.export_ply(filepath=str(out / "blender_identity.ply"))
        theirs.matrix_world = Matrix(placement_matrix().tolist())
        bpy.context.view_layer.update()
        bpy.ops.yonosplat.export_ply(filepath=str(out / "blender_placed.ply"))
        return {"theirs": [(n, t) for n, (t, _) in a.items()], "ours": [(n, t) for n, (t, _) in b.items()],
                "differences": differences, "their_type": theirs.data.type, "our_type": ours.data.type}

    @scenario("formats")
    def _():
        """Every splat format through the add-on's own operators, and Blender 5.3's SPZ importer."""
        record = {}
        for key, extension in (("spz", ".spz"), ("compressed_ply", ".compressed.ply"), ("splat", ".splat")):
            before = _snapshot()
            bpy.ops.yonosplat.import_ply(filepath=str(source))
            obj = new_objects(before)[0]
            select_only(obj)
            exported = out / f"exported{extension}"
            getattr(bpy.ops.yonosplat, f"export_{key}")(filepath=str(exported))
            before = _snapshot()
            getattr(bpy.ops.yonosplat, f"import_{key}")(filepath=str(exported))
            record[key] = {"type": new_objects(before)[0].type, "size": exported.stat().st_size}
        if native:  # Blender's own reader of our SPZ, beside its reader of the source PLY
            for label, operator, path in (("blender_spz", bpy.ops.wm.spz_import, out / "exported.spz"),
                                          ("blender_ply", bpy.ops.wm.ply_import, source)):
                before = _snapshot()
                operator(filepath=str(path))
                theirs = new_objects(before)[0]
                attributes = _attributes(theirs)
                np.savez(out / f"{label}.npz", **{name: values for name, (_, values) in attributes.items()})
                select_only(theirs)  # Blender's own splat objects go out through our export too
                bpy.ops.yonosplat.export_ply(filepath=str(out / f"{label}_exported.ply"))
        return record

    @scenario("cameras_round_trip")
    def _():
        cams = []
        collection = bpy.data.collections.new("probe cameras")
        bpy.context.scene.collection.children.link(collection)
        for i, (lens, shift_x, shift_y) in enumerate(((30.0, 0.0, 0.0), (42.0, 0.07, -0.03), (55.0, -0.05, 0.02))):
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
        report = {}
        for label, fmt, path in (("nerfstudio", "NERFSTUDIO", out / "transforms.json"),
                                 ("colmap", "COLMAP", out / "colmap")):
            bpy.ops.yonosplat.export_cameras(filepath=str(path), format=fmt)
            before = _snapshot()
            bpy.ops.yonosplat.import_cameras(filepath=str(path))
            imported = {o["yonosplat_image"]: o for o in new_objects(before) if o.type == "CAMERA"}
            errors = []
            for cam in cams:
                twin = imported[cam["yonosplat_image"]]
                errors.append(float(np.abs(np.array(twin.matrix_world) - np.array(cam.matrix_world)).max()))
                errors += [abs(getattr(twin.data, a) - getattr(cam.data, a)) for a in ("lens", "shift_x", "shift_y")]
            report[label] = {"count": len(imported), "max_error": max(errors)}
        return report

    @scenario("disable")
    def _():
        # A "pip" that would run for a minute, as Install Dependencies starts it: disabling
        # the add-on must stop it rather than leave it running behind Blender's back.
        deps_install = _addon("deps_install")
        slow = [sys.executable, "-c", "import time; print('Collecting slow', flush=True); time.sleep(60)"]
        job = deps_install.PipInstall(slow, bootstrap_pip=False).start()
        deadline = time.monotonic() + 30
        while job._process is None and time.monotonic() < deadline:
            time.sleep(0.05)
        bpy.ops.preferences.addon_disable(module=ADDON_MODULE)
        ended = job.wait(30)
        return {"operators_left": hasattr(bpy.types, "YONOSPLAT_OT_reconstruct"), "pip_ended": ended,
                "pip_error": type(job.error).__name__, "pip_exit": job._process.poll()}


def _addon(module: str):
    from importlib import import_module

    return import_module(f"{ADDON_MODULE}.yonosplat_addon.{module}")


if __name__ == "__main__":
    session(Path(sys.argv[1]), sys.argv[2], sys.argv[3])
