"""Editing a splat object's points in place, for either style (the Clean Up operators).

- `local_scene(obj)`: its Gaussians in object space (the readers export.py uses), and
  `SplatFields(obj)`, the same read one field at a time as a filter asks for them;
- `keep_points(obj, keep)`: remove the other points, carrying every point attribute over,
  so the object keeps its data block, materials, custom attributes, modifier and type;
- `apply_matrix(obj, matrix)`: bake a transform into positions, rotations, scales and SH
  bands (Apply Transform), one group of attributes at a time;
- `drop_sh_bands(obj, degree)` and `mark_points(obj, marked)` (a preview).

One attribute is held in numpy at a time while points are removed (a million splats of SH
degree 3 are about 225 MB per full copy of every field).
"""

from __future__ import annotations

import bpy
import numpy as np
from yonosplat.core import GaussianScene, GaussianTransform
from yonosplat.core.sh import num_sh_coeffs, sh_band_rotations, sh_degree_of
from yonosplat.io.parallel import row_blocks

from . import names
from .attributes import LAYOUTS, checked_attribute, read_named, read_values, write_values
from .export import is_splat_object, mesh_to_local_scene, not_a_splat_object, read_mesh_field
from .inputs import set_input
from .native import SH_PREFIX, is_native_splat_object, native_object_to_local_scene, read_native_field

# Set to 1 on the points a previewed filter would remove (any style); removed by the next real run.
PREVIEW_ATTRIBUTE = "yonosplat_removed"


def local_scene(obj) -> GaussianScene:
    """The object's Gaussians in object space (float32); the object must be in Object Mode."""
    if not is_splat_object(obj):
        raise not_a_splat_object(obj)
    if is_native_splat_object(obj):
        return native_object_to_local_scene(obj)
    return mesh_to_local_scene(obj.data)


class SplatFields:
    """The object's Gaussians in object space, each field read from its attributes when first
    asked for (``fields.means``, ``fields.sh``, ...). It stands in for a `GaussianScene` in the
    filters of ``yonosplat.edit``: one that looks at positions reads 12 MB of a million
    splats, not the 225 MB of every field."""

    def __init__(self, obj):
        if not is_splat_object(obj):
            raise not_a_splat_object(obj)
        self._obj, self.num_gaussians = obj, point_count(obj)
        self.extra = {}  # a Blender object carries no extra PLY properties for the filters

    def __getattr__(self, field: str):  # called only for a field not read yet
        if field not in GaussianScene.PER_GAUSSIAN:
            raise AttributeError(field)
        obj = self._obj
        values = read_native_field(obj, field) if is_native_splat_object(obj) else read_mesh_field(obj.data, field)
        setattr(self, field, values)
        return values

    @property
    def sh_degree(self) -> int:
        return sh_degree_of(self.sh.shape[-2])


def point_count(obj) -> int:
    return len(obj.data.points) if is_native_splat_object(obj) else len(obj.data.vertices)


def _sh_attribute_names(obj) -> list[str]:
    """The names of the object's SH coefficient attributes 1..K-1, in order."""
    prefix = SH_PREFIX if is_native_splat_object(obj) else names.SH_REST_PREFIX
    found = []
    while f"{prefix}{len(found)}" in obj.data.attributes:
        found.append(f"{prefix}{len(found)}")
    return found


def sh_degree(obj) -> int:
    return int(round(np.sqrt(len(_sh_attribute_names(obj)) + 1))) - 1


def _point_attributes(data) -> list:
    return [a for a in data.attributes if a.domain == "POINT" and not a.name.startswith(".")
            and a.data_type in LAYOUTS]


def keep_points(obj, keep: np.ndarray) -> None:
    """Remove every point where ``keep`` is False; all point attributes follow the points.

    Blender can only empty a mesh or point cloud and grow it again, so the kept points come
    back from a copy made first. The copy shares the arrays (Blender's implicit sharing) and
    costs no memory. Reading an array that something else shares makes a private copy of it,
    so the emptied object is evaluated before the copy is read: then the copy is the arrays'
    only owner, and the call needs memory for the kept points and one attribute, not for every
    field twice. If anything fails, every point is put back.
    """
    data, count = obj.data, point_count(obj)
    source = data.copy()
    try:
        _refill(data, source, count, keep)
    except BaseException:
        _refill(data, source, count, None)
        raise
    finally:
        (bpy.data.pointclouds if is_native_splat_object(obj) else bpy.data.meshes).remove(source)


def _refill(data, source, count: int, keep: np.ndarray | None) -> None:
    """Make ``data`` hold the points of ``source`` where ``keep`` (all of them for None), every
    point attribute but the preview's."""
    native = isinstance(data, bpy.types.PointCloud)
    if native:
        data.resize(0)
        data.update_tag()
    else:
        data.clear_geometry()
        data.update()
    bpy.context.evaluated_depsgraph_get()  # the evaluated object lets go of the old arrays
    kept = count if keep is None else int(np.count_nonzero(keep))
    if native:
        data.resize(kept)
    else:
        data.vertices.add(kept)
    for attribute in _point_attributes(source):
        if attribute.name == PREVIEW_ATTRIBUTE:
            continue
        target = data.attributes.get(attribute.name) or data.attributes.new(attribute.name, attribute.data_type,
                                                                             "POINT")
        values = read_values(attribute, count)
        write_values(target, values if keep is None else values[keep])
    if PREVIEW_ATTRIBUTE in data.attributes:
        data.attributes.remove(data.attributes[PREVIEW_ATTRIBUTE])
    if native:
        data.update_tag()
    else:
        data.update()


_ROWS_PER_BLOCK = 1 << 16  # rows moved at once: bounds the float64 work of a transform


def _blocks(count: int) -> list[slice]:
    return [slice(start, stop) for start, stop in row_blocks(count, _ROWS_PER_BLOCK)]


def apply_matrix(obj, matrix) -> int:
    """Bake the 4x4 ``matrix`` into the object's positions, rotations, scales and SH bands as
    `GaussianTransform` moves them; returns the number of splats.

    One group of attributes at a time (positions; scales with rotations; each SH band) is
    read, moved in blocks of rows and written back, so numpy holds at most the largest group
    (the 7 coefficients of SH band 3), not every field. Every attribute is checked, and the
    matrix too, before the first one is written.
    """
    move = GaussianTransform.of(matrix)
    data, count = obj.data, point_count(obj)
    native = is_native_splat_object(obj)
    scale, rotation = ("scale", "rotation") if native else (names.SCALE, names.ROTATION)
    rest = _sh_attribute_names(obj)
    band_turns = sh_band_rotations(move.sh_rotation, sh_degree_of(len(rest) + 1))
    if count == 0 or move.is_identity:
        return count
    for name, width in [("position", 3), (scale, 3), (rotation, 4)] + [(name, 3) for name in rest]:
        checked_attribute(data, name, width)

    means = read_named(data, "position", count, 3)
    for rows in _blocks(count):
        means[rows] = move.points(means[rows])
    write_values(data.attributes["position"], means)
    del means
    scales, rotations = read_named(data, scale, count, 3), read_named(data, rotation, count, 4)
    for rows in _blocks(count):
        scales[rows], rotations[rows] = move.frames(scales[rows], rotations[rows])
    write_values(data.attributes[scale], scales)
    write_values(data.attributes[rotation], rotations)
    del scales, rotations
    for band, turn in enumerate(band_turns, start=1):
        band_names = rest[band * band - 1:(band + 1) * (band + 1) - 1]  # attribute k is coefficient k + 1
        coefficients = np.empty((count, len(band_names), 3), dtype=np.float32)
        for k, name in enumerate(band_names):
            coefficients[:, k] = read_named(data, name, count, 3)
        for rows in _blocks(count):
            coefficients[rows] = np.einsum("jk,nkc->njc", turn, coefficients[rows].astype(np.float64))
        for k, name in enumerate(band_names):
            write_values(data.attributes[name], coefficients[:, k])
    if native:
        data.update_tag()
    else:
        data.update()
    return count


def drop_sh_bands(obj, degree: int) -> None:
    """Remove the SH coefficient attributes above ``degree`` (the caller checked it)."""
    data = obj.data
    for name in _sh_attribute_names(obj)[num_sh_coeffs(degree) - 1:]:
        data.attributes.remove(data.attributes[name])
    if not is_native_splat_object(obj):
        obj[names.SH_DEGREE_PROPERTY] = degree
        modifier = obj.modifiers.get(names.MODIFIER_NAME)
        if modifier is not None and modifier.node_group is not None:
            set_input(modifier, "SH Degree", degree)
        data.update()
    else:
        data.update_tag()


def mark_points(obj, marked: np.ndarray) -> None:
    """Preview: PREVIEW_ATTRIBUTE is 1 on the ``marked`` points; a mesh's selection is set to them
    too (Edit Mode shows them, and Delete removes them by hand)."""
    data = obj.data
    attribute = data.attributes.get(PREVIEW_ATTRIBUTE) or data.attributes.new(PREVIEW_ATTRIBUTE, "FLOAT", "POINT")
    write_values(attribute, marked.astype(np.float32))
    if not is_native_splat_object(obj):
        data.vertices.foreach_set("select", marked)
        data.update()
    else:
        data.update_tag()


__all__ = ["PREVIEW_ATTRIBUTE", "SplatFields", "apply_matrix", "drop_sh_bands", "keep_points", "local_scene",
           "mark_points", "point_count", "sh_degree"]
