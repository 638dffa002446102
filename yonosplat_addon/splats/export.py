"""Read a splat object back into a GaussianScene: what the user sees, in world space.

Two kinds of object hold Gaussians: the add-on's geometry-nodes mesh (one vertex per
Gaussian) and a native GAUSSIAN_SPLAT point cloud (Blender 5.3+, made by this add-on or
by Blender's own PLY and SPZ importers). Deleted points are simply absent. The
object's matrix is applied by ``GaussianScene.transformed``: positions, rotations,
scales and the SH bands all move with the object.
"""

from __future__ import annotations

import bpy
import numpy as np
from yonosplat.core import GaussianScene

from . import names
from .attributes import read_named, read_sh_bands
from .build import InputError
from .native import is_native_splat_object, native_object_to_local_scene


def is_splat_object(obj) -> bool:
    """A geometry-nodes splat mesh of this add-on, or any native Gaussian splat point cloud."""
    if obj is None:
        return False
    return (obj.type == "MESH" and bool(obj.get(names.MARKER_PROPERTY))) or is_native_splat_object(obj)


def splat_object_to_scene(obj: bpy.types.Object) -> GaussianScene:
    """The object's Gaussians in world space, float32."""
    if not is_splat_object(obj):
        raise not_a_splat_object(obj)
    matrix = np.array(obj.matrix_world, dtype=np.float64)
    if obj.mode == "EDIT":
        # Edits (deletions) live in the edit data until flushed back to the object's data.
        obj.update_from_editmode()
    if is_native_splat_object(obj):
        return native_object_to_local_scene(obj).transformed(matrix)
    if obj.mode != "EDIT":
        return mesh_to_local_scene(obj.data).transformed(matrix)
    # The mesh's attribute API shows the edit mesh while in edit mode: read a plain copy.
    snapshot = obj.data.copy()
    try:
        return mesh_to_local_scene(snapshot).transformed(matrix)
    finally:
        bpy.data.meshes.remove(snapshot)


def not_a_splat_object(obj) -> InputError:
    label = getattr(obj, "name", obj)
    return InputError(f"object {label!r} is not a Gaussian splat object; select one made by YoNoSplat "
                      f"(reconstruct or import a Gaussian PLY) or by Blender's PLY/SPZ import")


def mesh_to_local_scene(mesh) -> GaussianScene:
    """The Gaussians of a geometry-nodes splat mesh, in object space."""
    return GaussianScene(**{field: read_mesh_field(mesh, field) for field in GaussianScene.PER_GAUSSIAN})


_MESH_FIELDS = {"means": ("position", 3), "scales": (names.SCALE, 3), "rotations": (names.ROTATION, 4),
                "opacities": (names.OPACITY, 1)}


def read_mesh_field(mesh, field: str) -> np.ndarray:
    """One field of `GaussianScene` (a name in its PER_GAUSSIAN) of a geometry-nodes splat mesh."""
    count = len(mesh.vertices)
    if field == "sh":
        rest = []
        while names.sh_rest_name(len(rest)) in mesh.attributes:
            rest.append(names.sh_rest_name(len(rest)))
        return read_sh_bands(mesh, rest, count, read_named(mesh, names.SH_DC, count, 3))
    name, width = _MESH_FIELDS[field]
    values = read_named(mesh, name, count, width)
    return values.reshape(count) if width == 1 else values
