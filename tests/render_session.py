"""The Blender side of tests/test_addon_render.py: the splat object as users render it,
the camera path, Reconstruct's redo and its modal handlers, on one Blender release.

``python render_session.py OUT ZIP WORKER_PYTHON`` runs in the Python of one release,
installs the extension zip and records each scenario in OUT/results.json (scenario_log).
Reconstructions go through the worker backend of WORKER_PYTHON with the seeded ``tiny``
network. Inputs prepared by pytest: OUT/images/ (two PNGs) and OUT/cloud.npz (Gaussians).
Renders are left as PNGs under OUT for the pytest side to compare with the rasterizer.

Reading it: each ``@scenario("name")`` function returns the record ``name``; they run in
the order they are written, after ``install``, each given the one ``Shared``. A failing
scenario fails its tests with the Blender-side traceback, this file's failing line first.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import numpy as np
from blender_session import (ModalEvent, addon, drive_modal, install_zip, register_modal_probe, run_installed,
                             select_only, use_worker)
from scenario_log import Scenarios, error_message

RENDER_SIZE = (64, 48)
PATH_FRAMES_PER_CAMERA = 4
# Cameras for the path: positions, look-at targets, lenses (mm) and shifts; the third turns
# almost all the way round, the test of a path that must not flip.
PATH_CAMERAS = (
    ((0.0, -4.0, 0.5), (0.0, 0.0, 0.0), 35.0, (0.0, 0.0)),
    ((3.0, -3.0, 1.0), (0.2, 0.0, 0.0), 50.0, (0.05, -0.02)),
    ((0.5, 4.0, 0.2), (0.0, 0.1, 0.0), 28.0, (-0.03, 0.04)),
    ((-3.5, 0.5, 2.0), (0.0, 0.0, 0.3), 42.5, (0.0, 0.01)),
)


# ====================================================================== helpers (bpy)

def _snapshot() -> dict:
    import bpy

    kinds = ("objects", "meshes", "pointclouds", "cameras", "collections", "actions")
    snap = {kind: sorted(i.name for i in getattr(bpy.data, kind)) for kind in kinds}
    scene = bpy.context.scene
    snap["scene"] = [scene.frame_start, scene.frame_end, scene.render.fps, scene.render.engine,
                     scene.camera.name if scene.camera else None]
    return snap


def _look_at(position, target):
    from mathutils import Vector

    direction = Vector(target) - Vector(position)
    return direction.to_track_quat("-Z", "Y")


def add_path_cameras(collection) -> list:
    import bpy

    cameras = []
    for view, (position, target, lens, shift) in enumerate(PATH_CAMERAS):
        data = bpy.data.cameras.new(f"view {view}")
        data.lens, (data.shift_x, data.shift_y) = lens, shift
        obj = bpy.data.objects.new(f"view {view}", data)
        obj.location = position
        obj.rotation_mode = "QUATERNION"
        obj.rotation_quaternion = _look_at(position, target)
        obj["yonosplat_view"] = view
        collection.objects.link(obj)
        cameras.append(obj)
    bpy.context.view_layer.update()
    return cameras


def path_key_errors(path_camera, cameras, frames_per_camera: int) -> dict:
    """Largest differences between the path camera at each key frame and its input camera."""
    import bpy

    scene = bpy.context.scene
    pose, lens, shift = 0.0, 0.0, 0.0
    for index, camera in enumerate(cameras):
        scene.frame_set(1 + index * frames_per_camera)
        moved = np.array(path_camera.matrix_world)
        pose = max(pose, float(np.abs(moved - np.array(camera.matrix_world)).max()))
        lens = max(lens, abs(path_camera.data.lens - camera.data.lens))
        shift = max(shift, abs(path_camera.data.shift_x - camera.data.shift_x),
                    abs(path_camera.data.shift_y - camera.data.shift_y))
    return {"pose": pose, "lens": lens, "shift": shift}


def largest_turn_between_frames(path_camera) -> float:
    """The largest rotation (degrees) of the path camera from one frame to the next."""
    import bpy

    scene = bpy.context.scene
    largest, previous = 0.0, None
    for frame in range(scene.frame_start, scene.frame_end + 1):
        scene.frame_set(frame)
        rotation = path_camera.matrix_world.to_quaternion()
        if previous is not None:
            angle = float(np.degrees(rotation.rotation_difference(previous).angle))  # 0..360 about some axis
            largest = max(largest, min(angle, 360.0 - angle))
        previous = rotation
    return largest


def load_cloud(path: Path):
    from yonosplat.core import GaussianScene

    arrays = dict(np.load(path))
    return GaussianScene(**{key: arrays[key].astype(np.float32) for key in
                            ("means", "scales", "rotations", "opacities", "sh")})


def render_camera(scene, c2w: np.ndarray, K: np.ndarray):
    """A scene camera from OpenCV c2w and pixel K at RENDER_SIZE, made the active one."""
    import bpy
    from mathutils import Matrix

    camera_convert = addon("camera_convert")
    scene_builder = addon("scene_builder")
    data = bpy.data.cameras.new("render camera")
    scene_builder.apply_camera_settings(data, camera_convert.intrinsics_to_blender(K, *RENDER_SIZE))
    obj = bpy.data.objects.new("render camera", data)
    obj.matrix_world = Matrix(camera_convert.opencv_c2w_to_blender_matrix(c2w).tolist())
    scene.collection.objects.link(obj)
    scene.camera = obj
    scene.render.resolution_x, scene.render.resolution_y = RENDER_SIZE
    scene.render.resolution_percentage = 100
    return obj


def _empty_scene_with_collection(name: str):
    """A new empty file whose scene holds one new collection ``name``; returns (scene, collection)."""
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    collection = bpy.data.collections.new(name)
    scene.collection.children.link(collection)
    return scene, collection


# ====================================================================== the session (bpy)

@dataclass
class Shared:
    """What every scenario after ``install`` is given: the output folder and its inputs, the
    installed add-on's preferences (the worker backend set) and modules."""

    out: Path
    images: Path  # OUT/images: the two PNGs every reconstruction reads
    prefs: object
    splats: ModuleType
    jobs: ModuleType
    native: bool  # this Blender has native Gaussian splats (5.3 and later)

    @classmethod
    def of_installed_addon(cls, out: Path, worker_python: str) -> Shared:
        splats = addon("splats")
        jobs = addon("jobs")
        prefs = use_worker(worker_python)
        return cls(out=out, images=out / "images", prefs=prefs, splats=splats, jobs=jobs,
                   native=splats.native_splats_available())

    @property
    def styles(self) -> tuple:
        """The splat styles this Blender can build."""
        return ("GEOMETRY_NODES", "NATIVE") if self.native else ("GEOMETRY_NODES",)

    def cloud(self):
        """OUT/cloud.npz as the backend's GaussianScene."""
        return load_cloud(self.out / "cloud.npz")


scenario = Scenarios()  # @scenario("name") over f(shared) -> dict: the record "name", in the order written


def session(out: Path, zip_path: str, worker_python: str) -> None:
    """Install the zip, then run every scenario in order into OUT/results.json."""
    run_installed(out, lambda: install(zip_path), scenario,
                  lambda: Shared.of_installed_addon(out, worker_python))


def install(zip_path: str) -> dict:
    """The first record, "install": the others need the installed add-on."""
    return {"result": install_zip(zip_path), "native_available": addon("splats").native_splats_available(),
            "torch_imported": "torch" in sys.modules}


# ====================================================================== scenarios (bpy): the camera path

def _path_through(scene, cameras: list, kind: str) -> dict:
    """Camera Path of ``kind`` ("cameras" or "loop") through the selected cameras."""
    import bpy

    result = bpy.ops.yonosplat.camera_path(kind=kind, frames_per_camera=PATH_FRAMES_PER_CAMERA, fps=30)
    path_camera = scene.camera
    return {"result": sorted(result), "camera_is_new": path_camera not in cameras,
            "frames": [scene.frame_start, scene.frame_end], "fps": scene.render.fps,
            "key_errors": path_key_errors(path_camera, cameras, PATH_FRAMES_PER_CAMERA),
            "largest_turn_deg": largest_turn_between_frames(path_camera)}


def _orbit(shared: Shared, scene, collection) -> dict:
    """Camera Path's orbit round a selected splat object: how far the camera stays from its centre."""
    import bpy

    from yonosplat.core.camera_path import splat_center

    cloud = shared.cloud()
    splat = shared.splats.build_splats("splats", collection, cloud, style="GEOMETRY_NODES")
    select_only([splat])
    result = bpy.ops.yonosplat.camera_path(kind="orbit", orbit_frames=12)
    center = splat_center(cloud.means, cloud.opacities)  # the splats' centre the orbit goes round
    distances = []
    for frame in range(scene.frame_start, scene.frame_end + 1):
        scene.frame_set(frame)
        distances.append(float(np.linalg.norm(np.array(scene.camera.matrix_world.translation) - center)))
    return {"result": sorted(result), "frames": [scene.frame_start, scene.frame_end],
            "distance_spread": max(distances) - min(distances), "distance": distances[0]}


@scenario("camera_path")
def camera_path(shared: Shared) -> dict:
    """A path through four cameras (selected in reverse: view order counts), a loop, an orbit."""
    scene, collection = _empty_scene_with_collection("reconstruction")
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 320, 240, 100
    cameras = add_path_cameras(collection)
    select_only(list(reversed(cameras)))  # selection order must not matter: view order does
    record = {kind: _path_through(scene, cameras, kind) for kind in ("cameras", "loop")}
    record["orbit"] = _orbit(shared, scene, collection)
    return record


def _splats_all_deleted(shared: Shared, collection):
    """A geometry-nodes splat object with every splat deleted, as in Edit Mode."""
    import bmesh

    empty = shared.splats.build_splats("empty", collection, shared.cloud()[:1], style="GEOMETRY_NODES")
    mesh = bmesh.new()
    mesh.from_mesh(empty.data)
    bmesh.ops.delete(mesh, geom=list(mesh.verts), context="VERTS")
    mesh.to_mesh(empty.data)
    mesh.free()
    return empty


@scenario("camera_path_bad_input")
def camera_path_bad_input(shared: Shared) -> dict:
    """One camera is no path, and an empty splat object no orbit: an error each, nothing changed."""
    import bpy

    _, collection = _empty_scene_with_collection("lonely")
    camera = add_path_cameras(collection)[0]
    for other in list(collection.objects):
        if other.name != camera.name:
            bpy.data.objects.remove(other)
    bpy.context.view_layer.update()
    select_only([camera])
    before = _snapshot()
    one_camera = error_message(bpy.ops.yonosplat.camera_path, kind="cameras")
    one_camera_unchanged = _snapshot() == before
    select_only([_splats_all_deleted(shared, collection)])
    before_orbit = _snapshot()
    empty_orbit = error_message(bpy.ops.yonosplat.camera_path, kind="orbit")
    return {"one_camera": one_camera, "one_camera_unchanged": one_camera_unchanged,
            "empty_orbit": empty_orbit, "empty_orbit_unchanged": _snapshot() == before_orbit}


# ====================================================================== scenarios (bpy): EEVEE and engines

def _quick_look(shared: Shared, style: str, frame: dict) -> tuple[list, dict]:
    """Render Settings' Quick Look on a new file's splats of ``style``, rendered to
    OUT/eevee_STYLE.png from the pytest side's camera: the operator's result, what it set."""
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    obj = shared.splats.build_splats("splats", scene.collection, shared.cloud(), style=style, preview_density=1.0)
    render_camera(scene, frame["c2w"], frame["K"])
    bpy.context.view_layer.objects.active = obj
    result = sorted(bpy.ops.yonosplat.render_settings(purpose="QUICK_LOOK"))
    samples = scene.eevee.taa_render_samples
    scene.render.filepath = str(shared.out / f"eevee_{style}.png")
    started = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    return result, {"engine": scene.render.engine, "samples": samples, "seconds": time.perf_counter() - started,
                    "view_transform": scene.view_settings.view_transform}


def _other_releases_eevee(shared: Shared) -> dict:
    """The EEVEE engine name of the other Blender series is refused, the engine left as it was."""
    import bpy

    from yonosplat.errors import InputError

    other_release_eevee = "BLENDER_EEVEE" if bpy.app.version < (5, 0, 0) else "BLENDER_EEVEE_NEXT"
    scene = bpy.context.scene
    engine_before = scene.render.engine
    try:
        shared.splats.apply_splat_render_settings(scene, engine=other_release_eevee)
        record = {"missing_engine": None}
    except InputError as exc:
        record = {"missing_engine": str(exc)}
    record["engine_unchanged"] = scene.render.engine == engine_before
    return record


@scenario("eevee")
def eevee(shared: Shared) -> dict:
    """Quick Look in each splat style, then Final on the last scene, then the other release's EEVEE."""
    import bpy

    frame = dict(np.load(shared.out / "camera.npz"))
    record = {}
    for style in shared.styles:
        record[f"{style}_operator"], record[style] = _quick_look(shared, style, frame)
    result = bpy.ops.yonosplat.render_settings(purpose="FINAL", samples=4)
    scene = bpy.context.scene
    record["final"] = {"result": sorted(result), "engine": scene.render.engine, "samples": scene.cycles.samples,
                       "view_transform": scene.view_settings.view_transform}
    record.update(_other_releases_eevee(shared))
    return record


# ====================================================================== scenarios (bpy): redo

def reconstruct_counting_progress(shared: Shared, operator=None, **options) -> tuple[set, int, float, list]:
    """Reconstruct (OUT/images unless ``operator`` is given, which gets only ``options``): its
    result, how many progress events, seconds, the new splat objects."""
    import bpy

    if operator is None:
        operator, options = bpy.ops.yonosplat.reconstruct, {"directory": str(shared.images), **options}
    events = []
    listener = lambda job, stage, fraction: events.append(stage)  # noqa: E731 - a recorder
    shared.jobs.progress_listeners.append(listener)
    before = {o.name for o in bpy.data.objects}
    started = time.perf_counter()
    try:
        result = operator(**options)
    finally:
        shared.jobs.progress_listeners.remove(listener)
    made = [o for o in bpy.data.objects if o.name not in before and shared.splats.is_splat_object(o)]
    return result, len(events), time.perf_counter() - started, made


@scenario("redo")
def redo(shared: Shared) -> dict:
    """A run, then redos that change only the style, the prune threshold, then the input on disk."""
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)
    gaussians = shared.splats.splat_object_to_scene  # an object's Gaussians, read back
    record = {}
    _, record["first_events"], record["first_s"], made = reconstruct_counting_progress(
        shared, splat_style="GEOMETRY_NODES", prune_threshold=0.0)
    full = len(gaussians(made[0]).means)
    opacities = gaussians(made[0]).opacities
    record["first_type"] = made[0].type
    style = "NATIVE" if shared.native else "GEOMETRY_NODES"
    result, record["style_events"], record["style_s"], made = reconstruct_counting_progress(
        shared, splat_style=style, prune_threshold=0.0, preview_density=0.5)
    record["style_result"] = sorted(result)
    record["style_type"] = made[0].type
    record["style_gaussians"] = len(gaussians(made[0]).means)
    record["full_gaussians"] = full
    threshold = round(float(np.median(opacities)), 3)  # prunes about half
    _, record["prune_events"], _, made = reconstruct_counting_progress(
        shared, splat_style="GEOMETRY_NODES", prune_threshold=threshold)
    record["pruned_gaussians"] = len(gaussians(made[0]).means)
    record["expected_pruned"] = int(np.sum(opacities >= np.float32(threshold)))  # the property is float32
    changed = sorted(shared.images.iterdir())[0]
    os.utime(changed, ns=(time.time_ns(), time.time_ns() + 10**9))  # the input changed on disk
    _, record["changed_input_events"], _, _ = reconstruct_counting_progress(shared, splat_style="GEOMETRY_NODES")
    record["redo_options"] = list(bpy.types.YONOSPLAT_OT_reconstruct.REBUILD_OPTIONS)
    return record


# What Blender keeps of the last Reconstruct for its redo panel: the operator's properties
# after the run (bpy has no operator history without a window: recording_properties keeps them).
_finished_runs: list[dict] = []
RECORDED_PROPERTIES = ("directory", "filepaths", "video", "views", "use_scene_poses", "use_scene_intrinsics",
                       "checkpoint", "device", "prune_threshold", "preview_density", "z_up", "splat_style",
                       "model_preset", "kept_result")


@contextlib.contextmanager
def recording_properties():
    """Record Reconstruct's properties each time its execute returns. Wraps the registered
    class's own execute (registering a subclass would unbind Blender's operator from it)."""
    import bpy

    operator = bpy.types.YONOSPLAT_OT_reconstruct
    original = operator.execute

    def execute(self, context):
        result = original(self, context)
        _finished_runs.append({name: getattr(self, name) for name in RECORDED_PROPERTIES})
        return result

    operator.execute = execute
    try:
        yield
    finally:
        operator.execute = original


@scenario("redo_from_recorded_properties")
def redo_from_recorded_properties(shared: Shared) -> dict:
    """A run from the panel's values, then a redo as Blender makes it: the recorded properties
    with another density, after the panel's folder changed; then a redo whose result is gone."""
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)
    addon("redo_cache").clear()  # the redo scenario's result would be rebuilt, not run
    settings = bpy.context.scene.yonosplat
    settings.input_mode, settings.directory = "FOLDER", str(shared.images)
    first, record = {}, {}
    with recording_properties():
        result, first["events"], _, made = reconstruct_counting_progress(shared, bpy.ops.yonosplat.reconstruct)
    first["result"] = sorted(result)
    recorded = _finished_runs[-1]
    record["first"] = {**first, "gaussians": len(shared.splats.splat_object_to_scene(made[0]).means)}
    record["recorded_inputs"], record["kept_result"] = recorded["filepaths"], recorded["kept_result"]
    settings.directory = str(shared.out / "not there")  # the panel moves on; a redo must not read it
    redo, made = dict(recorded, preview_density=0.5), None
    result, record["redo_events"], _, made = reconstruct_counting_progress(shared, bpy.ops.yonosplat.reconstruct,
                                                                          **redo)
    record["redo_result"] = sorted(result)
    record["redo_gaussians"] = len(shared.splats.splat_object_to_scene(made[0]).means) if made else 0
    before = _snapshot()
    events = []
    listener = lambda job, stage, fraction: events.append(stage)  # noqa: E731 - a recorder
    shared.jobs.progress_listeners.append(listener)
    try:
        record["gone"] = error_message(bpy.ops.yonosplat.reconstruct, **dict(recorded, kept_result="result-gone"))
    finally:
        shared.jobs.progress_listeners.remove(listener)
    record["gone_events"], record["gone_unchanged"] = len(events), _snapshot() == before
    return record


# ====================================================================== scenarios (bpy): the job state machine

def request(shared: Shared, folder: Path | None = None):
    """A reconstruction request of ``folder`` (OUT/images by default) for the worker backend."""
    runner = addon("runner")
    return runner.ReconstructionRequest(inputs=[str(folder or shared.images)], preset="tiny", device="cpu",
                                        backend_mode="SUBPROCESS", worker_command=shared.prefs.worker_command)


def _job_runs(shared: Shared) -> dict:
    """A job while it runs (a second one is refused) and when it is done."""
    jobs = shared.jobs
    job = jobs.ReconstructionJob(request(shared)).start()
    record = {"running_after_start": not job.finished and jobs.active_job is job}
    try:
        jobs.ReconstructionJob(request(shared)).start()
        record["second_run"] = None
    except jobs.JobBusyError as exc:
        record["second_run"] = str(exc)
    stages = []
    while not job.poll():
        stages.append(job.stage)
        time.sleep(0.02)
    record["stages"] = sorted(set(stages))
    record["done"] = {"error": repr(job.error), "gaussians": job.outcome.reconstruction.num_gaussians,
                      "fraction": job.fraction}
    return record


def _job_fails(shared: Shared) -> dict:
    """A job on a folder with a broken image: finished, with its error and no outcome."""
    broken = shared.out / "broken"
    broken.mkdir(exist_ok=True)
    (broken / "view_0.png").write_bytes((shared.images / "view_0.png").read_bytes())
    (broken / "view_1.png").write_bytes(b"not a png")
    failing = shared.jobs.ReconstructionJob(request(shared, broken)).start()
    failing.wait(timeout=120)
    return {"finished": failing.finished, "error": f"{type(failing.error).__name__}: {failing.error}",
            "outcome": failing.outcome is None}


def _job_cancelled(shared: Shared) -> dict:
    """A job cancelled after its first progress, then a cancel with no job left."""
    jobs = shared.jobs
    cancelled = jobs.ReconstructionJob(request(shared)).start()
    first_progress = threading.Event()
    jobs.progress_listeners.append(lambda j, stage, fraction: j is cancelled and first_progress.set())
    first_progress.wait(timeout=60)
    record = {"cancel_asked": jobs.cancel_active()}
    cancelled.wait(timeout=120)
    jobs.progress_listeners.clear()
    record["cancelled"] = {"finished": cancelled.finished, "error": type(cancelled.error).__name__,
                           "outcome": cancelled.outcome is None}
    record["nothing_to_cancel"] = jobs.cancel_active()
    return record


@scenario("job_states")
def job_states(shared: Shared) -> dict:
    """ReconstructionJob without the operator: running, done, failed, cancelled."""
    record = _job_runs(shared)
    record["error"] = _job_fails(shared)
    record.update(_job_cancelled(shared))
    return record


# ====================================================================== scenarios (bpy): the operator's modal handlers

_modal_operators = []  # each probe that ran execute, the newest last


def register_probe_reconstruct() -> None:
    """The test's modal Reconstruct (``yonosplat_test.probe_reconstruct``); the modal scenario runs last."""
    import bpy

    register_modal_probe(bpy.types.YONOSPLAT_OT_reconstruct, "reconstruct",
                         lambda operator, context: operator._run(context, wait=False), _modal_operators)


def _start_modal(shared: Shared, **options):
    """Start the test's modal Reconstruct of OUT/images: the operator's result, and the running
    operator, its Esc area set as the area that started it (window pixels)."""
    import bpy

    started = bpy.ops.yonosplat_test.probe_reconstruct(directory=str(shared.images), splat_style="GEOMETRY_NODES",
                                                       **options)
    probe = _modal_operators[-1]
    probe._esc_area = (100, 100, 400, 300)
    return started, probe


def _modal_to_the_end(shared: Shared) -> dict:
    """Esc outside the area and other keys pass; timers until it finishes."""
    import bpy

    context = bpy.context
    settings = context.scene.yonosplat
    before = _snapshot()
    started, probe = _start_modal(shared)
    record = {"started": sorted(started), "panel_running": settings.running}
    record["esc_elsewhere"] = sorted(probe.modal(context, ModalEvent("ESC", "PRESS", 20, 20)))
    record["esc_elsewhere_cancelled"] = probe._job.cancel_event.is_set()
    record["key_passes"] = sorted(probe.modal(context, ModalEvent("A", "PRESS", 150, 150)))
    result, ticks = drive_modal(probe, context)
    record["finished"] = {"result": sorted(result), "ticks": ticks, "panel_running": settings.running,
                          "progress": settings.progress,
                          "new_objects": len(_snapshot()["objects"]) - len(before["objects"])}
    return record


def _modal_esc_here(shared: Shared):
    """Esc inside the area cancels, and the file is as it was; returns (record, the operator)."""
    import bpy

    context = bpy.context
    before = _snapshot()
    _, probe = _start_modal(shared, views=2, prune_threshold=0.001)  # not the kept run
    record = {"esc_here": sorted(probe.modal(context, ModalEvent("ESC", "PRESS", 150, 150)))}
    result, _ = drive_modal(probe, context)
    record["cancelled"] = {"result": sorted(result), "unchanged": _snapshot() == before,
                           "summary": context.scene.yonosplat.last_summary}
    return record, probe


def _cancel_waits_for_a_stubborn_job(shared: Shared, probe) -> dict:
    """The operator's cancel on a reconstruction that ignores cancel: what it waits for, and
    whether the add-on is free for the next run once the job ends unpolled."""
    import bpy

    jobs = shared.jobs
    release = threading.Event()
    waits = []

    class StubbornJob(jobs.ReconstructionJob):  # ignores cancel until the test lets it go
        def compute(self, progress, cancel):
            release.wait(timeout=60)

        def wait(self, timeout=None):
            waits.append(timeout)
            return super().wait(timeout)

    stubborn = StubbornJob(None).start()
    probe._job = stubborn
    probe.cancel(bpy.context)
    record = {"cancel_waits": list(waits), "job_still_running_after_cancel": stubborn._thread.is_alive()}
    release.set()
    stubborn._thread.join(timeout=10)  # the job ends; its operator is gone and polls it no more
    record["cancel_limit_s"] = jobs.CANCEL_WAIT_S
    record["cancel_after_end"] = jobs.cancel_active()
    try:
        StubbornJob(None).start()
        record["next_run"] = "started"
    except jobs.JobBusyError as exc:
        record["next_run"] = str(exc)
    return record


@scenario("modal")
def modal(shared: Shared) -> dict:
    """Reconstruct's modal handlers: a run to its end, Esc in its area, cancel's wait."""
    import bpy

    register_probe_reconstruct()
    bpy.ops.wm.read_homefile(use_empty=True)
    addon("redo_cache").clear()  # the redo scenario's result would be rebuilt, not run
    record = _modal_to_the_end(shared)
    esc_here, probe = _modal_esc_here(shared)
    record.update(esc_here)
    record.update(_cancel_waits_for_a_stubborn_job(shared, probe))
    return record


if __name__ == "__main__":
    session(Path(sys.argv[1]), sys.argv[2], sys.argv[3])
