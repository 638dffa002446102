"""The Blender side of tests/test_cleanup_blender.py: the Clean Up operators in one release's bpy.

``python cleanup_session.py OUT`` runs in the Python of one Blender release (bpy and numpy
only), registers the add-on's ops_cleanup from this repository, and on each kind of splat
object (the geometry-nodes mesh, the native point cloud and Blender 5.3's own PLY import)
runs the operators as a user would. OUT/source.ply is prepared by pytest; every scenario
records what it saw in OUT/results.json and exports files there, checked on the pytest side.

Each ``@scenario("name")`` function runs once per kind of object and is recorded as
``name_STYLE``; a failing one fails its tests with this file's failing line first.
"""

from __future__ import annotations

import functools
import sys
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from blender_session import select_only
from scenario_log import ScenarioLog, Scenarios, error_message

REPO = Path(__file__).resolve().parents[1]


def _addon():
    """yonosplat_addon from the repository, without registering its other parts."""
    sys.path.insert(0, str(REPO / "backend"))
    package = types.ModuleType("yonosplat_addon")
    package.__path__ = [str(REPO / "yonosplat_addon")]
    sys.modules.setdefault("yonosplat_addon", package)
    from yonosplat_addon import ops_cleanup

    ops_cleanup.register()
    return ops_cleanup


# ====================================================================== helpers (bpy)

def confidence(obj):
    """The custom point attribute ``make`` numbered 0..N-1: which source splats are left."""
    from yonosplat_addon.splats.points import point_count

    values = np.empty(point_count(obj), dtype=np.float32)
    obj.data.attributes["confidence"].data.foreach_get("value", values)
    return values


def kind(obj):
    return {"type": obj.type, "data_type": getattr(obj.data, "type", None),
            "modifiers": [m.type for m in obj.modifiers], "materials": len(obj.data.materials)}


@dataclass
class Shared:
    """What every scenario is given: the output folder, its source.ply as read by the backend,
    and the scene's collection."""

    out: Path
    source: object  # the backend's GaussianScene of OUT/source.ply
    collection: object  # bpy.context.scene.collection

    def make(self, style):
        """A fresh splat object of ``style``, active, with a custom attribute to follow the points."""
        import bpy

        from yonosplat_addon.splats import build_splats
        from yonosplat_addon.splats.points import point_count

        if style == "BLENDER":
            before = set(bpy.data.objects)
            bpy.ops.wm.ply_import(filepath=str(self.out / "source.ply"))
            obj = next(o for o in bpy.data.objects if o not in before)
        else:
            obj = build_splats(f"splats_{style}", self.collection, self.source, style=style)
        tag = obj.data.attributes.new("confidence", "FLOAT", "POINT")
        tag.data.foreach_set("value", np.arange(point_count(obj), dtype=np.float32))
        select_only([obj])
        return obj


# ====================================================================== the session (bpy)

scenario = Scenarios()  # @scenario("name") over f(shared, style) -> dict: the record "name_STYLE"


def session(out: Path) -> None:
    """Every scenario on each kind of splat object this release has, into OUT/results.json."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    operators = _addon()

    from yonosplat.io.formats import read_splats
    from yonosplat_addon.splats import native_splats_available

    record = ScenarioLog(out / "results.json", blender=bpy.app.version_string)
    shared = Shared(out=out, source=read_splats(out / "source.ply"), collection=bpy.context.scene.collection)
    styles = ["GEOMETRY_NODES"] + (["NATIVE", "BLENDER"] if native_splats_available() else [])
    for style in styles:
        for name, run in scenario.items():
            record(f"{name}_{style}")(functools.partial(run, shared, style))
    # Last: registering the probe subclass unbinds the installed operator's Python class.
    probe = register_probe_floaters()
    for style in styles:
        record(f"background_{style}")(functools.partial(background_filter, shared, style))
    # bpy 4.5 hangs at exit while an operator class is still registered: the probe first.
    _probes.clear()
    bpy.utils.unregister_class(probe)
    operators.unregister()


# ====================================================================== the floater filter, modally (bpy)

_probes = []  # each probe operator that started, the newest last
BACKGROUND_FLOATERS = {"voxel_size": 0.2, "opacity_cutoff": 0.3}  # what background_filter runs


def register_probe_floaters():
    """The test's modal Remove Floaters (``yonosplat_test.probe_floaters``), as if started from the
    area at window pixels (100, 100, 400, 300); returns its class."""
    import bpy
    from blender_session import register_modal_probe

    def start(operator, context):
        started = operator.invoke(context, None)
        operator._esc_area = (100, 100, 400, 300)
        return started

    return register_modal_probe(bpy.types.YONOSPLAT_OT_remove_floaters, "floaters", start, _probes)


def background_filter(shared: Shared, style: str) -> dict:
    """Remove Floaters modally (BACKGROUND_FLOATERS): to its end, Esc elsewhere and other keys
    passing, Esc over its area, and the object changed meanwhile."""
    import bpy
    from blender_session import ModalEvent, drive_modal

    from yonosplat_addon.splats.points import point_count

    context, record = bpy.context, {}
    options = BACKGROUND_FLOATERS
    obj = shared.make(style)
    record["started"] = sorted(bpy.ops.yonosplat_test.probe_floaters(**options))
    probe = _probes[-1]
    record["thread"] = probe._job._thread.name
    record["esc_elsewhere"] = sorted(probe.modal(context, ModalEvent("ESC", "PRESS", 20, 20)))
    record["key_passes"] = sorted(probe.modal(context, ModalEvent("A", "PRESS", 150, 150)))
    result, _ = drive_modal(probe, context)
    record["finished"], record["modal_kept"] = sorted(result), confidence(obj).astype(int).tolist()

    obj = shared.make(style)
    count = point_count(obj)
    bpy.ops.yonosplat_test.probe_floaters(**options)
    record["esc_here"] = sorted(_probes[-1].modal(context, ModalEvent("ESC", "PRESS", 150, 150)))
    record["esc_here_left"] = point_count(obj) == count and confidence(obj).astype(int).tolist() == list(range(count))

    obj = shared.make(style)
    count = point_count(obj)
    bpy.ops.yonosplat_test.probe_floaters(**options)
    obj.location.x += 1.0  # the user moves it while the mask is computed
    bpy.context.view_layer.update()
    result, _ = drive_modal(_probes[-1], context)
    record["moved"], record["moved_left"] = sorted(result), point_count(obj) == count

    obj = shared.make(style)
    count = point_count(obj)
    bpy.ops.yonosplat_test.probe_floaters(**options)
    opacity = obj.data.attributes["opacity" if style == "GEOMETRY_NODES" else "radiance:base"]
    values = np.empty(len(opacity.data) * (1 if style == "GEOMETRY_NODES" else 4), dtype=np.float32)
    field = "value" if style == "GEOMETRY_NODES" else "vector"
    opacity.data.foreach_get(field, values)
    opacity.data.foreach_set(field, values * 0.5)  # edited in place: same object, same count
    result, _ = drive_modal(_probes[-1], context)
    record["edited"], record["edited_left"] = sorted(result), point_count(obj) == count
    return record


# ====================================================================== scenarios (bpy)

@scenario("apply_transform")
def apply_transform(shared: Shared, style: str) -> dict:
    """Apply Transform on a placed object, exported as OUT/applied_STYLE.ply."""
    import bpy
    from addon_release_session import placement_matrix
    from mathutils import Matrix

    from yonosplat.io.formats import write_splats
    from yonosplat_addon.splats import splat_object_to_scene

    obj = shared.make(style)
    obj.matrix_world = Matrix(placement_matrix().tolist())
    bpy.context.view_layer.update()
    result = sorted(bpy.ops.yonosplat.apply_splat_transform())
    bpy.context.view_layer.update()
    identity = np.allclose(np.array(obj.matrix_world), np.eye(4))
    write_splats(shared.out / f"applied_{style}.ply", splat_object_to_scene(obj))
    return {"result": result, "identity": bool(identity), **kind(obj)}


@scenario("apply_transform_refused")
def apply_transform_refused(shared: Shared, style: str) -> dict:
    """Apply Transform on an object whose last SH band attribute lives on the wrong domain (a
    mesh's edges): refused before anything moves."""
    import bpy
    from mathutils import Matrix

    from yonosplat_addon.splats import names

    if style != "GEOMETRY_NODES":
        return {"skipped": "a point cloud has no other domain"}
    obj = shared.make(style)
    obj.matrix_world = Matrix.Translation((0.5, 0.0, 0.0))
    last = names.sh_rest_name(14)
    obj.data.attributes.remove(obj.data.attributes[last])
    obj.data.attributes.new(last, "FLOAT_VECTOR", "EDGE")
    positions = np.empty(len(obj.data.vertices) * 3, dtype=np.float32)
    obj.data.attributes["position"].data.foreach_get("vector", positions)
    message = error_message(bpy.ops.yonosplat.apply_splat_transform)
    after = np.empty_like(positions)
    obj.data.attributes["position"].data.foreach_get("vector", after)
    return {"message": message, "positions_kept": bool(np.array_equal(positions, after)),
            "matrix_kept": bool(np.allclose(np.array(obj.matrix_world)[:3, 3], (0.5, 0.0, 0.0)))}


@scenario("failed_removal")
def failed_removal(shared: Shared, style: str) -> dict:
    """keep_points made to fail half-way: handed indices instead of a boolean mask, it empties the
    object, then cannot write (one row more than it made room for). Every point must come back."""
    from yonosplat.io.formats import write_splats
    from yonosplat_addon.splats import splat_object_to_scene
    from yonosplat_addon.splats.points import keep_points, point_count

    obj = shared.make(style)
    before = kind(obj)
    try:
        keep_points(obj, np.arange(point_count(obj)))  # count_nonzero says one fewer than it indexes
        error = None
    except Exception as exc:  # what Blender raises for the size mismatch differs between releases
        error = f"{type(exc).__name__}: {exc}"
    write_splats(shared.out / f"failed_{style}.ply", splat_object_to_scene(obj))
    return {"error": error, "confidence": confidence(obj).astype(int).tolist(), "before": before, "after": kind(obj)}


@scenario("filters")
def filters(shared: Shared, style: str) -> dict:
    """Each filter in turn on one object (what is left after each), then the bad inputs;
    exports OUT/opacity_STYLE.ply and OUT/final_STYLE.ply."""
    import bpy

    from yonosplat.io.formats import write_splats
    from yonosplat_addon.splats import splat_object_to_scene
    from yonosplat_addon.splats.points import PREVIEW_ATTRIBUTE, point_count

    out = shared.out
    obj = shared.make(style)
    before = kind(obj)
    record = {"before": before, "count": point_count(obj)}
    # A preview marks what would go and changes nothing else.
    bpy.ops.yonosplat.remove_by_opacity(threshold=0.5, preview=True)
    marked = np.empty(point_count(obj), dtype=np.float32)
    obj.data.attributes[PREVIEW_ATTRIBUTE].data.foreach_get("value", marked)
    record["preview_count"], record["preview_marked"] = point_count(obj), np.flatnonzero(marked).tolist()
    bpy.ops.yonosplat.remove_by_opacity(threshold=0.5)
    record["opacity_kept"] = confidence(obj).astype(int).tolist()
    record["preview_attribute_left"] = PREVIEW_ATTRIBUTE in obj.data.attributes
    write_splats(out / f"opacity_{style}.ply", splat_object_to_scene(obj))
    record["after"] = kind(obj)
    # A box empty, turned and scaled, then a sphere empty.
    bpy.ops.object.empty_add(type="CUBE", location=(0.1, -0.2, 0.0), rotation=(0.3, 0.2, 0.5),
                             scale=(0.8, 0.6, 0.7))
    box = bpy.context.active_object
    select_only([obj])
    bpy.ops.yonosplat.remove_outside(bounds=box.name)
    record["box_kept"] = confidence(obj).astype(int).tolist()
    record["box_matrix"] = np.array(box.matrix_world).tolist()
    bpy.ops.object.empty_add(type="SPHERE", location=(0.0, 0.1, 0.1), radius=0.6)
    sphere = bpy.context.active_object
    select_only([obj])
    bpy.ops.yonosplat.remove_outside(bounds=sphere.name, invert=True)
    record["sphere_kept"] = confidence(obj).astype(int).tolist()
    record["sphere_matrix"], record["sphere_name"] = np.array(sphere.matrix_world).tolist(), sphere.name
    # Bad input: each one line, the object as it was.
    count = point_count(obj)
    sphere.scale = (0.0, 1.0, 1.0)
    bpy.context.view_layer.update()
    record["zero_volume"] = error_message(bpy.ops.yonosplat.remove_outside, bounds=sphere.name)
    record["remove_all"] = error_message(bpy.ops.yonosplat.remove_by_opacity, threshold=0.999)
    bpy.ops.yonosplat.reduce_sh(degree=1)
    record["sh_too_high"] = error_message(bpy.ops.yonosplat.reduce_sh, degree=2)
    record["unchanged_after_errors"] = point_count(obj) == count
    bpy.ops.yonosplat.remove_by_size(mode="PERCENT", percent=10.0)
    record["size_count"] = point_count(obj)
    bpy.ops.yonosplat.decimate(mode="COUNT", count=50)
    record["decimate_count"] = point_count(obj)
    bpy.ops.yonosplat.remove_floaters(voxel_size=0.2)
    bpy.ops.yonosplat.keep_largest_cluster(voxel_size=2.0, opacity_cutoff=0.5)
    record["final_count"] = point_count(obj)
    record["final"] = kind(obj)
    write_splats(out / f"final_{style}.ply", splat_object_to_scene(obj))
    plain = bpy.data.objects.new("plain mesh", bpy.data.meshes.new("plain mesh"))
    shared.collection.objects.link(plain)
    select_only([plain])
    record["not_splats"] = error_message(bpy.ops.yonosplat.remove_floaters)
    return record


if __name__ == "__main__":
    session(Path(sys.argv[1]))
