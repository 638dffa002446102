"""The add-on installed in real Blender (bpy module): every operator, end to end.

One subprocess of this very file (``python test_addon_blender.py --session OUT ZIP``)
installs the extension zip into a scratch BLENDER_USER_RESOURCES, runs every scenario
in turn and writes what it saw to OUT/results.json; the tests below check those
records. Scenarios use the real backend with the seeded random ``tiny`` network (no
trained weights are needed to test the plumbing) on small generated images.

Reading it: each ``@scenario("name")`` function runs in Blender and returns the record
``name``; the test right after it reads that record. They run in the order they are
written, and a few use what an earlier one left (named in their docstrings). A failing
scenario fails its tests with the Blender-side traceback, its failing line first.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass
from importlib import import_module
from pathlib import Path
from types import ModuleType

import numpy as np
from blender_session import ADDON_MODULE, select_only
from scenario_log import ScenarioLog, Scenarios, checked, error_message, load_results

ADDON_PACKAGE = ADDON_MODULE + ".yonosplat_addon"
OPERATORS = [
    "reconstruct", "cancel", "import_ply", "export_ply", "import_cameras", "export_cameras",
    "install_dependencies", "test_connection", "download_weights", "select_images",
]


# ====================================================================== helpers (bpy)

def _data_snapshot():
    import bpy

    kinds = ("objects", "meshes", "cameras", "images", "collections", "materials", "node_groups")
    snap = {kind: sorted(i.name for i in getattr(bpy.data, kind)) for kind in kinds}
    r = bpy.context.scene.render
    snap["render"] = [r.resolution_x, r.resolution_y, r.resolution_percentage]
    snap["children"] = sorted(c.name for c in bpy.context.scene.collection.children)
    return snap


def _write_images(folder: Path, count: int, size=(80, 60), seed=0, broken: str | None = None):
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(count):
        base = rng.integers(0, 255, (size[1] // 4, size[0] // 4, 3), dtype=np.uint8)
        Image.fromarray(base).resize(size, Image.NEAREST).save(folder / f"view_{i}.png")
    if broken:
        (folder / broken).write_bytes(b"this is not a png")
    return folder


def _random_gaussians(count: int, seed: int):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(count, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return {
        "means": rng.uniform(-1, 1, (count, 3)).astype(np.float32),
        "scales": rng.uniform(0.01, 0.1, (count, 3)).astype(np.float32),
        "rotations": q.astype(np.float32),
        "opacities": rng.uniform(0.05, 0.95, count).astype(np.float32),
        "sh": rng.normal(size=(count, 4, 3)).astype(np.float32) * 0.5,
    }


def _look_at_c2w(position, target):
    """OpenCV c2w for a camera at ``position`` looking at ``target`` (y down)."""
    z = np.asarray(target, float) - position
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, -1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, position
    return m


# ====================================================================== the session (bpy)

@dataclass
class Shared:
    """What every scenario after ``install`` is given: the output folder, the scene, the
    installed add-on's preferences and modules, and the two images of ``scene_a``."""

    out: Path
    prefs: object
    images: Path  # the folder of the generated image sets
    scene_a: Path  # two 80x60 images, the input of most reconstructions
    scene: object  # bpy.context.scene
    jobs: ModuleType
    runner: ModuleType
    scene_builder: ModuleType
    cli_command: ModuleType
    camera_convert: ModuleType

    @classmethod
    def of_installed_addon(cls, out: Path) -> Shared:
        """Raises KeyError when the add-on did not install: the session stops there, and
        every later test shows the process's stderr."""
        import bpy

        addon = sys.modules[ADDON_PACKAGE]
        modules = {name: import_module(f"{addon.__name__}.{name}")
                   for name in ("jobs", "runner", "scene_builder", "cli_command", "camera_convert")}
        prefs = bpy.context.preferences.addons[ADDON_MODULE].preferences
        images = out / "images"
        scene_a = _write_images(images / "scene_a", 2, seed=1)
        return cls(out=out, prefs=prefs, images=images, scene_a=scene_a, scene=bpy.context.scene, **modules)

    def module(self, name: str) -> ModuleType:
        """The installed add-on's module ``name`` (e.g. "preferences")."""
        return import_module(f"{ADDON_PACKAGE}.{name}")


scenario = Scenarios()  # @scenario("name") over f(shared) -> dict: the record "name", in the order written


def session(out: Path, zip_path: str) -> None:
    """The Blender side: install the zip, then run every scenario in order into OUT/results.json."""
    record = ScenarioLog(out / "results.json")
    record("install")(functools.partial(install, zip_path))
    shared = Shared.of_installed_addon(out)
    for name, run in scenario.items():
        record(name)(functools.partial(run, shared))


if __name__ != "__main__":
    import pytest

    @pytest.fixture(scope="module")
    def results(tmp_path_factory, extension_zip, run_bpy):
        out = tmp_path_factory.mktemp("addon_session")
        proc = run_bpy(__file__, "--session", out, extension_zip, timeout=900)
        return load_results(out / "results.json", proc)


# ====================================================================== scenarios (bpy), each with its test

def install(zip_path: str) -> dict:
    """The first scenario, recorded as "install": the others need the installed add-on."""
    import bpy

    result = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    return {
        "result": sorted(result),
        "enabled": ADDON_MODULE in bpy.context.preferences.addons,
        "operators": {op: hasattr(bpy.types, f"YONOSPLAT_OT_{op}") for op in OPERATORS},
        "panel": hasattr(bpy.types, "YONOSPLAT_PT_main"),
        "scene_settings": hasattr(bpy.context.scene, "yonosplat"),
        "torch_imported": "torch" in sys.modules,
        "addon_file": sys.modules[ADDON_MODULE].__file__,
    }


def test_install_registers_everything_without_torch(results):
    r = checked(results, "install")
    assert r["result"] == ["FINISHED"] and r["enabled"]
    assert all(r["operators"].values()), r["operators"]
    assert r["panel"] and r["scene_settings"]
    assert r["torch_imported"] is False
    assert "/extensions/user_default/yonosplat/" in r["addon_file"].replace(os.sep, "/")


@scenario("offline_buttons")
def offline_buttons(shared: Shared) -> dict:
    import bpy

    messages = {}
    for op in ("install_dependencies", "download_weights"):
        try:
            getattr(bpy.ops.yonosplat, op)()
            messages[op] = "ran"
        except RuntimeError as exc:
            messages[op] = str(exc)
    return {"online_access": bpy.app.online_access, "messages": messages}


def test_network_buttons_explain_why_they_are_disabled_offline(results):
    r = checked(results, "offline_buttons")
    assert r["online_access"] is False
    for message in r["messages"].values():
        assert "Online access is disabled" in message and "Allow Online Access" in message


@scenario("cancel_when_idle")
def cancel_when_idle(shared: Shared) -> dict:
    import bpy

    return {"result": sorted(bpy.ops.yonosplat.cancel())}


def test_cancel_without_a_run_reports_nothing_to_cancel(results):
    assert checked(results, "cancel_when_idle")["result"] == ["CANCELLED"]


@scenario("reconstruct")
def reconstruct(shared: Shared) -> dict:
    import bpy

    before = _data_snapshot()
    result = bpy.ops.yonosplat.reconstruct(directory=str(shared.scene_a), model_preset="tiny", device="cpu",
                                           z_up=True, preview_density=0.5)
    new = [c for c in bpy.data.collections if c.name not in before["collections"]]
    objects = [(o.name, o.type) for c in new for o in c.objects]
    splats = [o for c in new for o in c.objects if o.type == "MESH"]
    cams = [o for c in new for o in c.objects if o.type == "CAMERA"]
    return {
        "result": sorted(result),
        "collections": [c.name for c in new],
        "objects": objects,
        "splat_points": len(splats[0].data.vertices) if splats else 0,
        "splat_is_marked": bool(splats and splats[0].get("yonosplat_splats")),
        "camera_backgrounds": [bool(c.data.background_images and c.data.background_images[0].image) for c in cams],
        "camera_images": sorted(str(c.get("yonosplat_image")) for c in cams),
        "render": [shared.scene.render.resolution_x, shared.scene.render.resolution_y],
        "summary": shared.scene.yonosplat.last_summary,
        "torch_imported": "torch" in sys.modules,
    }


def test_reconstruct_in_background_creates_cameras_and_splats(results):
    r = checked(results, "reconstruct")
    assert r["result"] == ["FINISHED"]
    assert r["collections"] == ["scene_a"]
    assert sorted(t for _, t in r["objects"]) == ["CAMERA", "CAMERA", "MESH"]
    assert r["camera_images"] == ["view_0.png", "view_1.png"]
    assert all(r["camera_backgrounds"])
    assert r["splat_is_marked"] and r["splat_points"] > 0
    assert r["render"] == [80, 60]  # the input images' size
    assert f"{r['splat_points']:,} Gaussians from 2 views" in r["summary"]
    assert "model: tiny" in r["summary"] and "UNTRAINED" in r["summary"]  # the tiny preset is untrained


@scenario("reconstruct_video")
def reconstruct_video(shared: Shared) -> dict:
    import bpy
    import cv2

    video = shared.out / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    rng = np.random.default_rng(5)
    for _frame in range(10):
        writer.write(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    writer.release()
    before = set(bpy.data.collections.keys())
    result = bpy.ops.yonosplat.reconstruct(video=str(video), views=2, model_preset="tiny", device="cpu")
    new = [bpy.data.collections[n] for n in bpy.data.collections.keys() if n not in before]
    cams = [o for c in new for o in c.objects if o.type == "CAMERA"]
    backgrounds = [c.data.background_images[0].image for c in cams]
    return {"result": sorted(result), "collections": [c.name for c in new],
            "cameras": sorted(c.name for c in cams),
            "packed": [bool(image.packed_file) for image in backgrounds],
            "sizes": [list(image.size) for image in backgrounds]}


def test_reconstruct_from_video_packs_the_frames_as_backgrounds(results):
    r = checked(results, "reconstruct_video")
    assert r["result"] == ["FINISHED"] and r["collections"] == ["clip"]
    assert r["cameras"] == ["clip.avi#frame0000", "clip.avi#frame0009"]
    assert r["packed"] == [True, True] and r["sizes"] == [[64, 48], [64, 48]]


@scenario("projection")
def projection(shared: Shared) -> dict:
    """Leaves the collection "projection", whose cameras cameras_round_trip exports."""
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    from yonosplat.core import Cameras, GaussianScene
    from yonosplat.reconstruction import Reconstruction

    scene, camera_convert = shared.scene, shared.camera_convert
    # Two views: a landscape and a portrait image, both with off-centre principal points.
    sizes = np.array([[120, 80], [90, 160]], dtype=np.int32)
    Ks = np.array([[[110.0, 0, 52.3], [0, 110.0, 47.9], [0, 0, 1]],
                   [[140.0, 0, 38.2], [0, 140.0, 91.4], [0, 0, 1]]], dtype=np.float32)
    c2w = np.stack([_look_at_c2w(np.array([0.3, -0.2, -3.0]), [0, 0, 0]),
                    _look_at_c2w(np.array([2.5, -0.5, -1.5]), [0.1, 0, 0.2])]).astype(np.float32)
    g = _random_gaussians(50, seed=3)
    recon = Reconstruction(
        scene=GaussianScene(g["means"] * 0.3, g["scales"], g["rotations"], g["opacities"], g["sh"]),
        cameras=Cameras(c2w, Ks, sizes), view_index=np.zeros(50, np.int32),
        predicted_focal=Ks[:, [0, 1], [0, 1]], model_intrinsics=Ks, model_size=(224, 224),
    )
    outcome = shared.runner.ReconstructionOutcome(recon, ["land.png", "portrait.png"], [None, None], [])
    collection = shared.scene_builder.build_result(scene, outcome, "projection", z_up=True)
    cams = {o["yonosplat_image"]: o for o in collection.objects if o.type == "CAMERA"}
    errors = []
    for view, name in enumerate(["land.png", "portrait.png"]):
        width, height = (int(v) for v in sizes[view])
        scene.render.resolution_x, scene.render.resolution_y = width, height
        scene.render.resolution_percentage = 100
        for point in recon.scene.means[:10].astype(np.float64):
            expected = camera_convert.project_opencv(Ks[view], c2w[view], point)
            blender_point = camera_convert.ZUP_FROM_OPENCV[:3, :3] @ point
            ndc = world_to_camera_view(scene, cams[name], Vector(blender_point))
            got = np.array([ndc.x * width, (1.0 - ndc.y) * height])
            errors.append(float(np.max(np.abs(got - expected))))
    return {"max_error_px": max(errors), "points": len(errors)}


def test_imported_camera_projects_like_opencv_pinhole(results):
    r = checked(results, "projection")
    assert r["points"] == 20
    assert r["max_error_px"] < 0.01, r


@scenario("blender_camera_to_opencv")
def blender_camera_to_opencv(shared: Shared) -> dict:
    """Scene cameras used as known intrinsics: every sensor fit, both orientations."""
    import bpy
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    scene = shared.scene
    snapshot_cameras = shared.module("scene_cameras").snapshot_cameras
    errors = {}
    for fit in ("AUTO", "HORIZONTAL", "VERTICAL"):
        for width, height in ((120, 80), (90, 160)):
            data = bpy.data.cameras.new("probe")
            data.sensor_fit, data.sensor_width, data.sensor_height = fit, 36.0, 20.0
            data.lens, data.shift_x, data.shift_y = 40.0, 0.07, -0.04
            obj = bpy.data.objects.new("probe", data)
            scene.collection.objects.link(obj)
            obj.location, obj.rotation_euler = (0.3, -4.0, 0.5), (1.4, 0.1, 0.2)
            bpy.context.view_layer.update()
            scene.render.resolution_x, scene.render.resolution_y = width, height
            snap = snapshot_cameras([obj])[0]
            K, c2w = snap.intrinsics(width, height), snap.c2w()
            worst = 0.0
            for point in ((0.1, 0.05, 0.3), (-0.3, 0.2, 0.9), (0.5, 1.0, -0.2)):
                ndc = world_to_camera_view(scene, obj, Vector(point))
                got = np.array([ndc.x * width, (1.0 - ndc.y) * height])
                worst = max(worst, float(np.abs(got - shared.camera_convert.project_opencv(K, c2w, point)).max()))
            errors[f"{fit} {width}x{height}"] = worst
            bpy.data.objects.remove(obj)
            bpy.data.cameras.remove(data)
    return {"errors": errors}


def test_scene_cameras_convert_to_opencv_for_every_sensor_fit(results):
    errors = checked(results, "blender_camera_to_opencv")["errors"]
    assert len(errors) == 6 and max(errors.values()) < 0.01, errors


@scenario("reconstruct_fails_unchanged")
def reconstruct_fails_unchanged(shared: Shared) -> dict:
    import bpy

    bad = _write_images(shared.images / "scene_bad", 2, seed=2, broken="view_9.png")
    before = _data_snapshot()
    messages = []
    for context in ("EXEC_DEFAULT", "INVOKE_DEFAULT"):  # a script, and the panel button (no window here)
        try:
            bpy.ops.yonosplat.reconstruct(context, directory=str(bad), model_preset="tiny", device="cpu")
            messages.append(None)
        except RuntimeError as exc:
            messages.append(str(exc))
    return {"messages": messages, "unchanged": _data_snapshot() == before,
            "summary": shared.scene.yonosplat.last_summary}


def test_failing_reconstruct_changes_nothing(results):
    r = checked(results, "reconstruct_fails_unchanged")
    for message in r["messages"]:
        assert message is not None and "view_9.png" in message
    assert r["unchanged"]
    assert r["summary"].startswith("Failed:")


@scenario("cancel_from_thread")
def cancel_from_thread(shared: Shared) -> dict:
    import threading

    import bpy

    jobs = shared.jobs
    fired = []

    def cancel_from_another_thread(job, stage, fraction):
        if not fired:
            thread = threading.Thread(target=lambda: fired.append(jobs.cancel_active()))
            thread.start()
            thread.join()

    before = _data_snapshot()
    jobs.progress_listeners.append(cancel_from_another_thread)
    try:
        result = bpy.ops.yonosplat.reconstruct(directory=str(shared.scene_a), model_preset="tiny", device="cpu")
    finally:
        jobs.progress_listeners.remove(cancel_from_another_thread)
    return {"result": sorted(result), "fired": fired, "unchanged": _data_snapshot() == before,
            "summary": shared.scene.yonosplat.last_summary}


def test_cancel_from_another_thread_stops_the_run_and_changes_nothing(results):
    r = checked(results, "cancel_from_thread")
    assert r["fired"] == [True]
    assert r["result"] == ["CANCELLED"]
    assert r["unchanged"]
    assert "Cancelled" in r["summary"]


@scenario("scene_cameras_mismatch")
def scene_cameras_mismatch(shared: Shared) -> dict:
    import bpy

    cams = []
    for name in ("other_a", "other_b", "other_c"):
        cam = bpy.data.objects.new(name, bpy.data.cameras.new(name))
        shared.scene.collection.objects.link(cam)
        cams.append(cam)
    select_only(cams)
    before = _data_snapshot()
    try:
        bpy.ops.yonosplat.reconstruct(directory=str(shared.scene_a), model_preset="tiny", use_scene_poses=True)
        message = None
    except RuntimeError as exc:
        message = str(exc)
    unchanged = _data_snapshot() == before
    for cam in cams:
        bpy.data.objects.remove(cam)
    return {"message": message, "unchanged": unchanged}


def test_unmatched_scene_cameras_get_a_clear_report(results):
    r = checked(results, "scene_cameras_mismatch")
    assert r["message"] and "3 camera(s) in the selection (other_a, other_b, other_c) do not match 2 image(s)" in r["message"]
    assert r["unchanged"]


@scenario("scene_cameras_known_poses")
def scene_cameras_known_poses(shared: Shared) -> dict:
    import bpy
    from mathutils import Matrix, Vector

    cams = []
    positions = [(-1.0, -6.0, 1.5), (0.0, -6.5, 1.6), (1.0, -6.0, 1.5)]
    for i, position in enumerate(positions):
        data = bpy.data.cameras.new(f"view_{i}")
        data.lens, data.shift_x = 35.0 + i, 0.05 * i
        cam = bpy.data.objects.new(f"view_{i}", data)
        # Blender cameras look down their -Z with +Y up: aim each at (0, 0, 1).
        aim = (Vector((0.0, 0.0, 1.0)) - Vector(position)).to_track_quat("-Z", "Y")
        cam.matrix_world = Matrix.Translation(position) @ aim.to_matrix().to_4x4()
        shared.scene.collection.objects.link(cam)
        cams.append(cam)
    bpy.context.view_layer.update()
    matrices_before = [np.array(c.matrix_world) for c in cams]
    select_only(list(reversed(cams)))
    result = bpy.ops.yonosplat.reconstruct(directory=str(shared.scene_a), model_preset="tiny", device="cpu",
                                           use_scene_poses=True, use_scene_intrinsics=True, z_up=True)
    collection = bpy.data.collections[-1]
    new_objects = [(o.name, o.type) for o in collection.objects]
    splat = next(o for o in collection.objects if o.type == "MESH")
    points = np.empty(len(splat.data.vertices) * 3, np.float32)
    splat.data.vertices.foreach_get("co", points)
    points = points.reshape(-1, 3) @ np.array(splat.matrix_world)[:3, :3].T + np.array(splat.matrix_world)[:3, 3]
    in_front = np.zeros(len(points), bool)
    for cam in cams:
        c2w = shared.camera_convert.blender_matrix_to_opencv_c2w(cam.matrix_world)
        depth = (points - c2w[:3, 3]) @ c2w[:3, 2]
        in_front |= depth > 0
    moved = max(float(np.abs(np.array(c.matrix_world) - m).max()) for c, m in zip(cams, matrices_before))
    for cam in cams:
        bpy.data.objects.remove(cam)
    return {"result": sorted(result), "new_objects": new_objects, "cameras_moved": moved,
            "fraction_in_front": float(in_front.mean()), "splat_matrix_is_identity":
            bool(np.allclose(np.array(splat.matrix_world), np.eye(4)))}


def test_known_scene_cameras_stay_and_the_result_lands_in_their_frame(results):
    r = checked(results, "scene_cameras_known_poses")
    assert r["result"] == ["FINISHED"]
    assert [t for _, t in r["new_objects"]] == ["MESH"]  # no duplicate cameras
    assert r["cameras_moved"] == 0.0
    assert r["splat_matrix_is_identity"]  # Z-up is not applied on top of Blender poses
    assert r["fraction_in_front"] > 0.99


@scenario("ply_round_trip")
def ply_round_trip(shared: Shared) -> dict:
    """Writes OUT/in.ply, which ply_bad_inputs imports again."""
    import bmesh
    import bpy

    from yonosplat.io.ply import read_ply, write_ply

    out = shared.out
    g = _random_gaussians(500, seed=4)
    write_ply(out / "in.ply", **g)
    result_import = bpy.ops.yonosplat.import_ply(filepath=str(out / "in.ply"))
    obj = bpy.context.view_layer.objects.active
    result_export = bpy.ops.yonosplat.export_ply(filepath=str(out / "out.ply"))
    a, b = read_ply(out / "in.ply"), read_ply(out / "out.ply")
    field = (lambda c, k: c[k] if isinstance(c, dict) else getattr(c, k))
    diffs = {k: float(np.max(np.abs(np.asarray(field(a, k)) - np.asarray(field(b, k))))) for k in g}
    # Deleted points stay deleted and the object transform is applied.
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    bm.verts.ensure_lookup_table()
    bmesh.ops.delete(bm, geom=[bm.verts[i] for i in range(0, 500, 2)], context="VERTS")
    bm.to_mesh(obj.data)
    bm.free()
    obj.location = (1.0, 2.0, 3.0)
    bpy.context.view_layer.update()
    bpy.ops.yonosplat.export_ply(filepath=str(out / "edited.ply"))
    c = read_ply(out / "edited.ply")
    kept_means = np.asarray(field(c, "means"))
    expected = g["means"][1::2] + np.array([1.0, 2.0, 3.0], np.float32)
    return {"import": sorted(result_import), "export": sorted(result_export), "diffs": diffs,
            "edited_count": int(len(kept_means)),
            "edited_error": float(np.max(np.abs(np.sort(kept_means, axis=0) - np.sort(expected, axis=0))))}


def test_ply_round_trip_through_blender_is_exact(results):
    r = checked(results, "ply_round_trip")
    assert r["import"] == ["FINISHED"] and r["export"] == ["FINISHED"]
    assert max(r["diffs"].values()) < 1e-5, r["diffs"]
    assert r["edited_count"] == 250 and r["edited_error"] < 1e-5


@scenario("ply_bad_inputs")
def ply_bad_inputs(shared: Shared) -> dict:
    """Imports ply_round_trip's OUT/in.ply; leaves the file OUT/a_file, which batch_command writes under."""
    import bpy
    from test_edges import _raw_ply

    out = shared.out
    plain = out / "plain.ply"
    plain.write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                     "property float z\nend_header\n0 0 0\n")
    bpy.ops.yonosplat.import_ply(filepath=str(out / "in.ply"))  # a splat object to export
    before = _data_snapshot()
    try:
        bpy.ops.yonosplat.import_ply(filepath=str(plain))
        import_message = None
    except RuntimeError as exc:
        import_message = str(exc)
    unchanged = _data_snapshot() == before
    blocker = out / "a_file"
    blocker.write_text("x")
    try:
        bpy.ops.yonosplat.export_ply(filepath=str(blocker / "cannot.ply"))
        export_message = None
    except RuntimeError as exc:
        export_message = str(exc)
    folder = out / "a_folder.ply"
    folder.mkdir()
    folder_message = error_message(bpy.ops.yonosplat.export_ply, filepath=str(folder))
    # The same NaN check as the command line (one shared reader).
    nan_ply = out / "nan.ply"
    _raw_ply(nan_ply, "scale_2", float("nan"), rows=slice(3, None))
    before = _data_snapshot()
    nan_message = error_message(bpy.ops.yonosplat.import_ply, filepath=str(nan_ply))
    return {"import_message": import_message, "unchanged": unchanged, "export_message": export_message,
            "folder_message": folder_message, "plain": str(plain), "folder": str(folder),
            "nan_message": nan_message, "nan_unchanged": _data_snapshot() == before}


def test_ply_without_gaussians_and_unwritable_paths_are_reported(results):
    r = checked(results, "ply_bad_inputs")
    assert r["import_message"] and "plain.ply" in r["import_message"]
    assert r["unchanged"]
    assert r["export_message"] and "cannot.ply" in r["export_message"]
    assert r["import_message"].count(r["plain"]) == 1  # the path once, not twice
    message = r["folder_message"]
    assert message and message.count(r["folder"]) == 1 and "is a folder" in message
    assert ".tmp" not in message and "Errno" not in message
    assert "nan.ply" in r["nan_message"] and "17 NaN or infinite value(s) in scale_*" in r["nan_message"]
    assert "vertex 3" in r["nan_message"] and r["nan_unchanged"]


@scenario("cameras_round_trip")
def cameras_round_trip(shared: Shared) -> dict:
    """Exports and re-imports the cameras that projection left."""
    import bpy

    out = shared.out
    cams = [o for o in bpy.data.collections["projection"].objects if o.type == "CAMERA"]
    select_only(cams)
    bpy.ops.yonosplat.export_cameras(filepath=str(out / "transforms.json"), format="NERFSTUDIO")
    bpy.ops.yonosplat.export_cameras(filepath=str(out / "colmap"), format="COLMAP")
    report = {}
    for label, path in (("nerfstudio", out / "transforms.json"), ("colmap", out / "colmap")):
        names_before = set(bpy.data.collections.keys())
        bpy.ops.yonosplat.import_cameras(filepath=str(path))
        collection = next(bpy.data.collections[n] for n in bpy.data.collections.keys() if n not in names_before)
        imported = {o["yonosplat_image"]: o for o in collection.objects}
        errors = []
        for cam in cams:
            twin = imported[cam["yonosplat_image"]]
            errors.append(float(np.abs(np.array(twin.matrix_world) - np.array(cam.matrix_world)).max()))
            for attr in ("lens", "shift_x", "shift_y"):
                errors.append(abs(getattr(twin.data, attr) - getattr(cam.data, attr)))
        report[label] = {"count": len(imported), "max_error": max(errors)}
    return report


def test_cameras_round_trip_through_both_formats(results):
    r = checked(results, "cameras_round_trip")
    for fmt in ("nerfstudio", "colmap"):
        assert r[fmt]["count"] == 2
        assert r[fmt]["max_error"] < 1e-4, r


@scenario("worker_thread_job")
def worker_thread_job(shared: Shared) -> dict:
    import threading
    import time

    jobs = shared.jobs
    threads = set()
    listener = lambda job, stage, fraction: threads.add(threading.current_thread().name)  # noqa: E731
    jobs.progress_listeners.append(listener)
    try:
        job = jobs.ReconstructionJob(shared.runner.ReconstructionRequest(inputs=[str(shared.scene_a)], preset="tiny",
                                                                         device="cpu"))
        job.start()
        stages, polls, deadline = set(), 0, time.monotonic() + 300
        while not job.poll() and time.monotonic() < deadline:
            stages.add(job.stage)
            polls += 1
            time.sleep(0.02)
    finally:
        jobs.progress_listeners.remove(listener)
    return {"finished": job.finished, "error": repr(job.error), "threads": sorted(threads),
            "main_thread": threading.current_thread().name, "polls": polls,
            "gaussians": job.outcome.reconstruction.num_gaussians if job.outcome else 0}


def test_job_runs_the_backend_off_the_main_thread(results):
    r = checked(results, "worker_thread_job")
    assert r["finished"] and r["error"] == "None" and r["gaussians"] > 0
    assert r["threads"] == ["yonosplat-reconstruct"] and r["main_thread"] == "MainThread"


@scenario("worker_process_mode")
def worker_process_mode(shared: Shared) -> dict:
    import bpy

    prefs, runner, scene_a = shared.prefs, shared.runner, shared.scene_a
    backend_path = shared.module("backend_path")
    prefs.backend_mode = "SUBPROCESS"
    prefs.worker_command = f"{sys.executable} -m yonosplat.worker --preset tiny --device cpu"
    # A bare Blender has neither Pillow nor OpenCV: None in sys.modules makes them unavailable,
    # so the images must go to the worker as file bytes.
    hidden = {name: sys.modules.get(name) for name in ("PIL", "cv2")}
    sys.modules.update({name: None for name in hidden})
    try:
        missing = backend_path.missing_modules_for_images()
        connection = sorted(bpy.ops.yonosplat.test_connection(wait=True))
        before = set(bpy.data.collections.keys())
        result = bpy.ops.yonosplat.reconstruct(filepaths="\n".join(str(scene_a / f"view_{i}.png") for i in range(2)))
        new = [bpy.data.collections[n] for n in bpy.data.collections.keys() if n not in before]
        kinds = sorted(o.type for c in new for o in c.objects)
        images = sorted(str(o.get("yonosplat_image")) for c in new for o in c.objects if o.type == "CAMERA")
        # A folder listed here, without OpenCV, comes in the backend's natural order.
        folder = Path(tempfile.mkdtemp())
        for name in ("shot10.png", "shot2.png", "Shot1.png", "shot2b.png"):
            shutil.copy(scene_a / "view_0.png", folder / name)
        _, folder_order, _, _ = runner._image_files_as_bytes(runner.ReconstructionRequest(inputs=[str(folder)]))
    finally:
        for name, module in hidden.items():
            if module is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module
        prefs.backend_mode, prefs.worker_command = "IN_PROCESS", ""
        runner.close_workers()
    return {"connection": connection, "result": sorted(result), "kinds": kinds, "images": images,
            "missing_image_modules": sorted(missing), "folder_order": folder_order}


def test_worker_process_mode_reconstructs_through_the_worker_without_image_libraries(results):
    r = checked(results, "worker_process_mode")
    assert r["connection"] == ["FINISHED"] and r["result"] == ["FINISHED"]
    assert r["kinds"] == ["CAMERA", "CAMERA", "MESH"] and r["images"] == ["view_0.png", "view_1.png"]
    assert r["missing_image_modules"] == ["PIL", "cv2"]  # so the files went to the worker as bytes
    assert r["folder_order"] == ["Shot1.png", "shot2.png", "shot2b.png", "shot10.png"]


@scenario("test_connection")
def connection_test(shared: Shared) -> dict:
    import bpy

    shared.prefs.model_preset = "tiny"
    try:
        return {"result": sorted(bpy.ops.yonosplat.test_connection(wait=True)),
                "status": shared.module("preferences").connection_status}
    finally:
        shared.prefs.model_preset = ""


def test_test_connection_reports_the_backend(results):
    r = checked(results, "test_connection")
    assert r["result"] == ["FINISHED"] and r["status"].startswith("backend OK") and "torch" in r["status"]


@scenario("test_connection_silent_worker")
def connection_test_silent_worker(shared: Shared) -> dict:
    """A worker that never answers: the operator returns while the test still waits, the
    main thread stays free, and cancelling ends the wait and the worker."""
    import time

    import bpy

    prefs, runner = shared.prefs, shared.runner
    preferences = shared.module("preferences")
    prefs.backend_mode = "SUBPROCESS"
    prefs.worker_command = f'{sys.executable} -c "import time; time.sleep(600)"'
    try:
        result = sorted(bpy.ops.yonosplat.test_connection())
        job = preferences.connection_job
        pending_after_return = not job.poll()
        timer_registered = bpy.app.timers.is_registered(preferences.poll_connection_job)
        # bpy as a module runs no event loop, so timers never fire by themselves here:
        # call the registered callback as Blender would, while the main thread keeps working.
        intervals, main_thread_steps = [], 0
        for _ in range(5):
            intervals.append(preferences.poll_connection_job())
            main_thread_steps += 1
            time.sleep(0.1)
        status_while_waiting = preferences.connection_status
        job.cancel()
        finished = job.wait(timeout=60)
        after = preferences.poll_connection_job()
        client = next(iter(runner._worker_clients.values()), None)
        return {"result": result, "pending_after_return": pending_after_return, "timer": timer_registered,
                "intervals": intervals, "steps": main_thread_steps, "waiting_status": status_while_waiting,
                "finished": finished, "after": after, "status": preferences.connection_status,
                "error": type(job.error).__name__, "worker_gone": client is None or client._conn is None}
    finally:
        prefs.backend_mode, prefs.worker_command = "IN_PROCESS", ""
        runner.close_workers()


def test_test_connection_runs_in_the_background_and_cancels(results):
    r = checked(results, "test_connection_silent_worker")
    assert r["result"] == ["FINISHED"]  # control came back ...
    assert r["pending_after_return"] and r["timer"]  # ... while the test still waits on its timer
    assert r["intervals"] == [0.2] * 5 and r["steps"] == 5 and r["waiting_status"].startswith("testing")
    assert r["finished"] and r["after"] is None
    assert r["error"] == "Cancelled" and r["status"] == "connection test cancelled"
    assert r["worker_gone"]


@scenario("batch_command")
def batch_command(shared: Shared) -> dict:
    """Writes under ply_bad_inputs's file OUT/a_file, which must fail."""
    import contextlib
    import io

    import bpy

    out, scene_a, cli_command = shared.out, shared.scene_a, shared.cli_command
    blend = out / "batch" / "scene.blend"
    objects_before = set(bpy.data.objects.keys())
    code = cli_command.main(["reconstruct", str(scene_a / "view_0.png"), str(scene_a / "view_1.png"),
                             "--out", str(blend), "--preset", "tiny", "--device", "cpu", "--zup"])
    new_objects = sorted((o.name, o.type) for o in bpy.data.objects if o.name not in objects_before)
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        bad = cli_command.main(["reconstruct", str(scene_a), "--out", str(out / "a_file" / "x.blend"),
                                "--preset", "tiny"])
    # The saved file opens and holds the reconstruction.
    with bpy.data.libraries.load(str(blend)) as (data_from, _data_to):
        saved = {"objects": list(data_from.objects), "cameras": list(data_from.cameras)}
    return {"code": code, "exists": blend.is_file(), "saved": saved, "new_objects": new_objects, "bad_code": bad,
            "bad_stderr": stderr.getvalue(), "leftovers": [p.name for p in blend.parent.iterdir() if p.name.startswith(".")]}


def test_batch_command_writes_a_blend_and_reports_bad_output(results):
    r = checked(results, "batch_command")
    assert r["code"] == 0 and r["exists"] and not r["leftovers"]
    assert sorted(t for _, t in r["new_objects"]) == ["CAMERA", "CAMERA", "MESH"]
    assert {name for name, _ in r["new_objects"]} <= set(r["saved"]["objects"])
    assert r["bad_code"] == 2 and "error:" in r["bad_stderr"] and "x.blend" in r["bad_stderr"]


@scenario("disable")
def disable(shared: Shared) -> dict:
    """The last scenario: the add-on is gone after it."""
    import bpy

    bpy.ops.preferences.addon_disable(module=ADDON_MODULE)
    return {"operators_left": [op for op in OPERATORS if hasattr(bpy.types, f"YONOSPLAT_OT_{op}")],
            "panel_left": hasattr(bpy.types, "YONOSPLAT_PT_main")}


def test_disable_unregisters_everything(results):
    r = checked(results, "disable")
    assert r["operators_left"] == [] and r["panel_left"] is False


# ====================================================================== outside the session

def test_demo_writes_blend_render_and_fidelity(tmp_path, repo_root):
    import subprocess

    # The demo's Blender step as tools/setup.sh runs it: a script path, with bpy as a module.
    script = repo_root / "tools" / "blender_demo.py"
    proc = subprocess.run([sys.executable, str(script), str(tmp_path / "demo"), "--preset", "tiny", "--device",
                           "cpu", "--render-width", "32", "--samples", "2", "--views", "2"],
                          capture_output=True, text=True, timeout=600,
                          env=dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user")))
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((tmp_path / "demo" / "demo.json").read_text())
    assert Path(summary["blend"]).is_file() and Path(summary["render"]).is_file()
    assert summary["gaussians"] > 0 and summary["views"] == 2
    assert summary["psnr_cycles_vs_rasterizer"] is not None
    assert f"gaussians: {summary['gaussians']}" in proc.stdout.splitlines()  # what it wrote, printed
    from PIL import Image

    assert Image.open(summary["render"]).size == tuple(summary["render_size"])


def test_blender_p_script_reports_bad_output_without_running(tmp_path, repo_root):
    import subprocess

    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    script = repo_root / "tools" / "blender_reconstruct.py"
    proc = subprocess.run([sys.executable, str(script), "--", str(tmp_path), "--out", str(blocker / "s.blend")],
                          capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user")))
    assert proc.returncode == 2, proc.stderr
    assert "reconstruct: error:" in proc.stderr and "s.blend" in proc.stderr


if __name__ == "__main__" and "--session" in sys.argv:
    session(Path(sys.argv[sys.argv.index("--session") + 1]), sys.argv[sys.argv.index("--session") + 2])
