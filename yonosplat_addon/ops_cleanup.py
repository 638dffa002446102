"""Clean Up operators on the active Gaussian splat object (either style, Blender's own included).

Each filter operator computes a mask of the splats to keep with the backend's numpy-only
``yonosplat.edit`` (the same code as ``yonosplat filter``), then removes the others with
``splats.points.keep_points``. All of them can be undone; with Preview on they only mark
what they would remove (``yonosplat_removed`` = 1, and the selection of a mesh). Every
check runs before the object is touched, so a refused filter leaves it as it was.

Sizes (splat sizes, voxel sizes) are in world units: the object's scale is taken out
before the filter runs in object space.

The floater and cluster filters take seconds on a million splats. Started from the UI, they
find the splats to remove on a background thread (``jobs.JobOperator``): the viewport stays
responsive, the status bar shows the filter, Esc over the area that started it cancels with
nothing changed, and the splats are removed on the main thread once the mask is known, if
the object is still as it was. Scripts and the redo panel run them to the end at once.
"""

from __future__ import annotations

import functools
import zlib

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty
from mathutils import Matrix

from . import jobs, reporting


def _object_scale(obj) -> float:
    """How many world units one object unit is (the cube root of the matrix's volume change)."""
    return float(abs(np.linalg.det(np.array(obj.matrix_world, dtype=np.float64)[:3, :3])) ** (1 / 3))


class _OnSplatObject:
    """Shared by every Clean Up operator: it needs a splat object, active and in Object Mode."""

    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        from .splats import is_splat_object

        obj = context.active_object
        if not is_splat_object(obj):
            name = f"'{obj.name}' is not a Gaussian splat object" if obj else "No active object"
            cls.poll_message_set(f"{name}: make a YoNoSplat or Blender splat object active")
            return False
        if obj.mode != "OBJECT":
            cls.poll_message_set("Leave Edit Mode first")
            return False
        return True


class _SplatFilter(_OnSplatObject):
    """A filter: ``keep_mask`` says which splats stay; execute removes the rest or previews them."""

    label = "filter"
    preview: BoolProperty(name="Preview", default=False,
                          description="Only mark the splats this would remove (attribute 'yonosplat_removed', and "
                                      "the selection in Edit Mode); nothing is removed")

    def keep_mask(self, context, obj, gaussians) -> np.ndarray:
        raise NotImplementedError

    def execute(self, context):
        from .splats import points

        obj = context.active_object
        try:
            keep = self.keep_mask(context, obj, points.SplatFields(obj))  # reads only the fields it looks at
        except Exception as exc:
            return reporting.report_failure(self, exc, f"cannot clean up {obj.name!r}")
        return self.apply_mask(obj, keep)

    def apply_mask(self, obj, keep: np.ndarray) -> set:
        """Remove (or, with Preview, mark) the splats ``keep`` leaves out, and report how many."""
        from yonosplat.edit import kept_or_fail

        from .splats import points

        try:
            removed, total = int(len(keep) - np.count_nonzero(keep)), len(keep)
            if self.preview:
                points.mark_points(obj, ~keep)
                self.report({"INFO"}, f"YoNoSplat: the {self.label} would remove {removed:,} of {total:,} splats "
                                      f"(marked; turn Preview off to remove them)")
                return {"FINISHED"}
            kept_or_fail(keep, self.label)
            if removed:
                points.keep_points(obj, keep)
        except Exception as exc:
            return reporting.report_failure(self, exc, f"cannot clean up {obj.name!r}")
        self.report({"INFO"}, f"YoNoSplat: the {self.label} removed {removed:,} of {total:,} splats "
                              f"({total - removed:,} left)")
        return {"FINISHED"}


class YONOSPLAT_OT_remove_by_opacity(_SplatFilter, bpy.types.Operator):
    """Remove the splats of the active splat object whose opacity is below a threshold"""

    bl_idname = "yonosplat.remove_by_opacity"
    bl_label = "Remove Faint Splats"
    label = "opacity filter"
    threshold: FloatProperty(name="Opacity Below", default=0.05, min=0.001, max=0.999, precision=3,
                             description="Splats less opaque than this are removed")

    def keep_mask(self, context, obj, gaussians):
        from yonosplat.edit import value_mask

        return value_mask(gaussians, "opacity", "gte", self.threshold)


class YONOSPLAT_OT_remove_by_size(_SplatFilter, bpy.types.Operator):
    """Remove the largest splats of the active splat object: above a size, or the largest share"""

    bl_idname = "yonosplat.remove_by_size"
    bl_label = "Remove Large Splats"
    label = "size filter"
    mode: EnumProperty(name="By", items=[("SIZE", "Size", "Splats whose largest standard deviation exceeds a size"),
                                         ("PERCENT", "Largest %", "The given share of the largest splats")],
                       default="PERCENT")
    max_size: FloatProperty(name="Largest Size", default=0.5, min=1e-6, subtype="DISTANCE", unit="LENGTH",
                            description="Largest standard deviation to keep, in world units")
    percent: FloatProperty(name="Largest %", default=1.0, min=0.0, max=100.0, subtype="PERCENTAGE",
                           description="Share of the splats, the largest first, to remove")

    def keep_mask(self, context, obj, gaussians):
        from yonosplat.edit import size_mask

        if self.mode == "SIZE":
            return size_mask(gaussians, max_size=self.max_size / _object_scale(obj))
        return size_mask(gaussians, largest_percent=self.percent)


class YONOSPLAT_OT_remove_outside(_SplatFilter, bpy.types.Operator):
    """Remove the splats outside a bounding object: a Cube or Sphere empty, or any object's bounding box"""

    bl_idname = "yonosplat.remove_outside"
    bl_label = "Remove Outside Object"
    label = "bounding-object filter"
    bounds: StringProperty(name="Bounding Object",
                           description="A Cube or Sphere empty, or an object whose bounding box is used; "
                                       "empty: the other selected object")
    invert: BoolProperty(name="Remove Inside", default=False, description="Remove the splats inside instead")

    def draw(self, context):
        layout = self.layout
        layout.prop_search(self, "bounds", context.scene, "objects")
        layout.prop(self, "invert")
        layout.prop(self, "preview")

    def keep_mask(self, context, obj, gaussians):
        from yonosplat.edit import in_box_mask, in_sphere_mask
        from yonosplat.errors import InputError

        bounds = context.scene.objects.get(self.bounds) if self.bounds else next(
            (o for o in context.selected_objects if o is not obj), None)
        if bounds is None or bounds is obj:
            raise InputError(f"no bounding object: name one ({self.bounds!r} is not in the scene)" if self.bounds else
                             "no bounding object: select it too (the splat object active), or name it")
        to_bounds = np.array(bounds.matrix_world.inverted_safe() @ obj.matrix_world, dtype=np.float64)
        if abs(np.linalg.det(np.array(bounds.matrix_world, dtype=np.float64)[:3, :3])) < 1e-12:
            raise InputError(f"bounding object {bounds.name!r} has zero volume (a zero scale); scale it up")
        if bounds.type == "EMPTY":
            size = bounds.empty_display_size
            if size <= 0:
                raise InputError(f"bounding object {bounds.name!r} has zero volume (display size 0); enlarge it")
            if bounds.empty_display_type == "SPHERE":
                keep = in_sphere_mask(gaussians, (0.0, 0.0, 0.0), size, world_to_sphere=to_bounds)
            elif bounds.empty_display_type == "CUBE":
                keep = in_box_mask(gaussians, (-size,) * 3, (size,) * 3, world_to_box=to_bounds)
            else:
                raise InputError(f"bounding empty {bounds.name!r} is drawn as {bounds.empty_display_type.title()}; "
                                 f"set its display to Cube or Sphere")
        else:
            corners = np.array([tuple(corner) for corner in bounds.bound_box], dtype=np.float64)
            low, high = corners.min(axis=0), corners.max(axis=0)
            if not (high - low > 0).all():
                raise InputError(f"bounding object {bounds.name!r} has zero volume (its bounding box is flat); "
                                 f"use an object with depth on every axis, or a Cube empty")
            keep = in_box_mask(gaussians, low, high, world_to_box=to_bounds)
        return ~keep if self.invert else keep


class _MaskJob(jobs.BackgroundJob):
    """A filter's mask, computed on a background thread by ``compute_mask()`` from arrays read
    beforehand on the main thread (the thread never touches Blender's data)."""

    thread_name = "yonosplat-filter"

    def __init__(self, compute_mask, stage: str):
        super().__init__(stage)
        self._compute_mask = compute_mask

    def compute(self, progress, cancel):
        compute_mask, self._compute_mask = self._compute_mask, None  # its arrays are freed once it is done
        return compute_mask(stop=cancel.is_set)  # Esc stops the work within a block


class _VoxelFilter(jobs.JobOperator, _SplatFilter):
    """The floater and cluster filters: ``mask_function`` (made on the main thread) maps a scene
    to its mask; from the UI it runs on a background thread (see the module's text)."""

    _target: tuple = ()  # the object's state when the filter started (_state_of), and _checksum of its values

    def mask_function(self, context, obj):
        raise NotImplementedError

    def keep_mask(self, context, obj, gaussians):
        return self.mask_function(context, obj)(gaussians)

    def invoke(self, context, event):
        from yonosplat.core import GaussianScene

        from .splats import points

        obj = context.active_object
        try:
            compute = self.mask_function(context, obj)
            fields = points.SplatFields(obj)
            # What the voxel filters read, as plain arrays; no SH (a zero band that takes no memory).
            scene = GaussianScene(means=fields.means, scales=fields.scales, rotations=fields.rotations,
                                  opacities=fields.opacities,
                                  sh=np.broadcast_to(np.zeros((1, 1, 3), np.float32), (fields.num_gaussians, 1, 3)))
        except Exception as exc:
            return reporting.report_failure(self, exc, f"cannot clean up {obj.name!r}")
        self._target = self._state_of(obj) + (_checksum(scene),)
        return self.run_job(context, _MaskJob(functools.partial(compute, scene), f"{self.label}: finding splats"))

    def modal(self, context, event):
        if self.escape_cancels(event):  # only a mask was being computed: drop it, and stop at once
            self._job.cancel()
            self._end_modal(context)
            self.report({"INFO"}, f"YoNoSplat: the {self.label} was cancelled; nothing was changed")
            return {"CANCELLED"}
        return super().modal(context, event)

    def job_finished(self, context, job) -> set:
        from .splats import points

        name = self._target[0]
        if job.error is not None:
            return reporting.report_failure(self, job.error, f"cannot clean up {name!r}")
        obj = bpy.data.objects.get(name)
        state = () if obj is None else self._state_of(obj)
        if state and state == self._target[:-1]:  # the same object: are its values the same too?
            state += (_checksum(points.SplatFields(obj)),)
        if state != self._target:
            self.report({"WARNING"}, f"YoNoSplat: {name!r} changed while the {self.label} ran, so nothing was "
                                     f"removed; run it again")
            return {"CANCELLED"}
        return self.apply_mask(obj, job.outcome)

    @staticmethod
    def _state_of(obj) -> tuple:
        from .splats import is_splat_object, points

        if not is_splat_object(obj) or obj.mode != "OBJECT":
            return ()
        return obj.name, obj.data.as_pointer(), points.point_count(obj), tuple(map(tuple, obj.matrix_world))


def _checksum(fields) -> int:
    """CRC-32 of the values the voxel filters read: an edit made while one runs changes it."""
    crc = 0
    for name in ("means", "scales", "rotations", "opacities"):
        crc = zlib.crc32(np.ascontiguousarray(getattr(fields, name)).view(np.uint8), crc)
    return crc


def _voxel_size(default: float, description: str):
    return FloatProperty(name="Voxel Size", default=default, min=1e-4, subtype="DISTANCE", unit="LENGTH",
                         description=description)


def _solid_from(default: float):
    return FloatProperty(name="Solid From", default=default, min=0.001, max=1.0, precision=3,
                         description="A voxel is solid when the splats in it reach this opacity")


def _counts_from(default: float, description: str):
    return FloatProperty(name="Counts From", default=default, min=0.0, max=1.0, precision=4, description=description)


class _VoxelSettings:
    """The voxel grid of the floater and cluster filters (their own defaults are on each operator)."""

    def voxel_arguments(self, obj) -> dict:
        return {"voxel_size": self.voxel_size / _object_scale(obj), "opacity_cutoff": self.opacity_cutoff,
                "min_contribution": self.min_contribution}


class YONOSPLAT_OT_remove_floaters(_VoxelSettings, _VoxelFilter, bpy.types.Operator):
    """Remove floaters: splats that add to no solid voxel of the active splat object"""

    bl_idname = "yonosplat.remove_floaters"
    bl_label = "Remove Floaters"
    label = "floater filter"
    voxel_size: _voxel_size(0.05, "Side of the voxels in world units")
    opacity_cutoff: _solid_from(0.1)
    min_contribution: _counts_from(1 / 255, "Smallest opacity a splat must add to a solid voxel to stay")

    def mask_function(self, context, obj):
        from yonosplat.edit import floaters_mask

        return functools.partial(floaters_mask, **self.voxel_arguments(obj))


class YONOSPLAT_OT_keep_largest_cluster(_VoxelSettings, _VoxelFilter, bpy.types.Operator):
    """Keep only the largest connected cluster of the active splat object (or the one at the 3D cursor)"""

    bl_idname = "yonosplat.keep_largest_cluster"
    bl_label = "Keep Largest Cluster"
    label = "cluster filter"
    voxel_size: _voxel_size(0.5, "Side of the voxels in world units; gaps narrower than this are bridged")
    opacity_cutoff: _solid_from(0.999)
    min_contribution: _counts_from(0.1, "Smallest opacity a splat must add to the cluster to stay")
    at_cursor: BoolProperty(name="At 3D Cursor", default=False,
                            description="Keep the cluster nearest the 3D cursor instead of the largest")

    def mask_function(self, context, obj):
        from yonosplat.edit import cluster_mask

        seed = None
        if self.at_cursor:
            seed = tuple(obj.matrix_world.inverted_safe() @ context.scene.cursor.location)
        return functools.partial(cluster_mask, seed=seed, **self.voxel_arguments(obj))


class YONOSPLAT_OT_decimate(_SplatFilter, bpy.types.Operator):
    """Keep only the most important splats (opacity times their largest cross-section) of the active splat object"""

    bl_idname = "yonosplat.decimate"
    bl_label = "Decimate Splats"
    label = "decimation"
    mode: EnumProperty(name="Keep", items=[("PERCENT", "Percentage", "A share of the splats"),
                                           ("COUNT", "Count", "A number of splats")], default="PERCENT")
    percent: FloatProperty(name="Keep %", default=50.0, min=0.0, max=100.0, subtype="PERCENTAGE")
    count: IntProperty(name="Keep", default=100000, min=0)

    def keep_mask(self, context, obj, gaussians):
        from yonosplat.edit import decimate_mask

        if self.mode == "COUNT":
            return decimate_mask(gaussians, count=self.count)
        return decimate_mask(gaussians, percent=self.percent)


class YONOSPLAT_OT_reduce_sh(_OnSplatObject, bpy.types.Operator):
    """Drop the active splat object's SH bands above a degree (less memory; the base colour stays)"""

    bl_idname = "yonosplat.reduce_sh"
    bl_label = "Reduce SH Degree"
    degree: IntProperty(name="SH Degree", default=0, min=0, max=3,
                        description="Highest SH band to keep (0: the base colour only)")

    def execute(self, context):
        from yonosplat.errors import InputError

        from .splats import points

        obj = context.active_object
        try:
            current = points.sh_degree(obj)
            if self.degree > current:
                raise InputError(f"SH degree {self.degree} is not available: {obj.name!r} has SH degree {current}; "
                                 f"choose 0 to {current}")
            points.drop_sh_bands(obj, self.degree)
        except Exception as exc:
            return reporting.report_failure(self, exc, f"cannot clean up {obj.name!r}")
        self.report({"INFO"}, f"YoNoSplat: SH degree {current} -> {self.degree} on {obj.name!r} (no splat removed)")
        return {"FINISHED"}


class YONOSPLAT_OT_apply_splat_transform(_OnSplatObject, bpy.types.Operator):
    """Bake the active splat object's transform into its splats (positions, rotations, scales and SH bands) and
    leave it with the identity, so that it looks the same and exports the same"""

    bl_idname = "yonosplat.apply_splat_transform"
    bl_label = "Apply Transform to Splats"

    def execute(self, context):
        from .splats import points

        obj = context.active_object
        matrix = obj.matrix_basis.copy()
        try:
            count = points.apply_matrix(obj, np.array(matrix, dtype=np.float64))
        except Exception as exc:
            return reporting.report_failure(self, exc, f"cannot apply the transform of {obj.name!r}")
        obj.matrix_basis = Matrix.Identity(4)
        for child in obj.children:  # they stay where they were, as with Blender's own Apply
            child.matrix_parent_inverse = matrix @ child.matrix_parent_inverse
        self.report({"INFO"}, f"YoNoSplat: baked the transform of {obj.name!r} into {count:,} splats")
        return {"FINISHED"}


classes = (YONOSPLAT_OT_remove_by_opacity, YONOSPLAT_OT_remove_by_size, YONOSPLAT_OT_remove_outside,
           YONOSPLAT_OT_remove_floaters, YONOSPLAT_OT_keep_largest_cluster, YONOSPLAT_OT_reduce_sh,
           YONOSPLAT_OT_decimate, YONOSPLAT_OT_apply_splat_transform)
OPERATORS = [cls.bl_idname for cls in classes]

register, unregister = bpy.utils.register_classes_factory(classes)
