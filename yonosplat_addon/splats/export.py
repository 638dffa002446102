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
        label = getattr(obj, "name", obj)
        raise InputError(f"object {label!r} is not a Gaussian splat object; select one made by YoNoSplat "
                         f"(reconstruct or import a Gaussian PLY) or by Blender's PLY/SPZ import")
    matrix = np.array(obj.matrix_world, dtype=np.float64)
    if obj.mode == "EDIT":
        # Edits (deletions) live in the edit data until flushed back to the object's data.
        obj.update_from_editmode()
    if is_native_splat_object(obj):
        return native_object_to_local_scene(obj).transformed(matrix)
    if obj.mode != "EDIT":
        return _mesh_to_scene(obj.data).transformed(matrix)
    # The mesh's attribute API shows the edit mesh while in edit mode: read a plain copy.
    snapshot = obj.data.copy()
    try:
        return _mesh_to_scene(snapshot).transformed(matrix)
    finally:
        bpy.data.meshes.remove(snapshot)


def _mesh_to_scene(mesh) -> GaussianScene:
    count = len(mesh.vertices)
    bands = [_read(mesh, names.SH_DC, "vector", count, 3)]
    while names.sh_rest_name(len(bands) - 1) in mesh.attributes:
        bands.append(_read(mesh, names.sh_rest_name(len(bands) - 1), "vector", count, 3))
    return GaussianScene(
        means=_read(mesh, "position", "vector", count, 3),
        scales=_read(mesh, names.SCALE, "vector", count, 3),
        rotations=_read(mesh, names.ROTATION, "value", count, 4),
        opacities=_read(mesh, names.OPACITY, "value", count, 1).reshape(count),
        sh=np.stack(bands, axis=1),
    )


def _read(mesh, name: str, field: str, count: int, width: int) -> np.ndarray:
    if count == 0:  # every point deleted: Blender drops even the position attribute
        return np.zeros((0, width), dtype=np.float32)
    attribute = mesh.attributes.get(name)
    if attribute is None:
        raise InputError(f"mesh {mesh.name!r} has no {name!r} attribute; it is not a complete YoNoSplat "
                         f"Gaussian object (rebuild it by importing its PLY again)")
    values = np.empty(count * width, dtype=np.float32)
    attribute.data.foreach_get(field, values)
    return values.reshape(count, width)
