"""Editing a splat object's points in place, for either style (the Clean Up operators).

- `local_scene(obj)`: its Gaussians in object space (the readers export.py uses), and
  `SplatFields(obj)`, the same read one field at a time as a filter asks for them;
- `keep_points(obj, keep)`: remove the other points, carrying every point attribute over,
  so the object keeps its data block, materials, custom attributes, modifier and type;
- `apply_matrix(obj, matrix)`: bake a transform into positions, rotations, scales and SH
  bands (Apply Transform), through `write_fields(obj, gaussians)`;
- `drop_sh_bands(obj, degree)` and `mark_points(obj, marked)` (a preview).

One attribute is held in numpy at a time while points are removed: a million splats of
SH degree 3 are about 250 MB per full copy.
"""

from __future__ import annotations

import bpy
import numpy as np
from yonosplat.core import GaussianScene
from yonosplat.core.sh import num_sh_coeffs, sh_degree_of

from . import names
from .attributes import LAYOUTS, read_values, write_values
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
    """Remove every point where ``keep`` is False; all point attributes follow the points."""
    data = obj.data
    if PREVIEW_ATTRIBUTE in data.attributes:
        data.attributes.remove(data.attributes[PREVIEW_ATTRIBUTE])
    count, kept = len(keep), int(np.count_nonzero(keep))
    if is_native_splat_object(obj):
        # A point cloud shrinks keeping its first points: move the kept ones to the front.
        for attribute in _point_attributes(data):
            values = read_values(attribute, count)
            values[:kept] = values[keep]
            write_values(attribute, values)
        data.resize(kept)
        data.update_tag()
        return
    # A mesh cannot drop vertices through its API: read the kept values, clear, add them back.
    saved = [(a.name, a.data_type, read_values(a, count)[keep]) for a in _point_attributes(data)]
    data.clear_geometry()
    data.vertices.add(kept)
    for name, data_type, values in saved:
        attribute = data.attributes.get(name) or data.attributes.new(name, data_type, "POINT")
        write_values(attribute, values)
    data.update()


_ROWS_PER_BLOCK = 1 << 16


def apply_matrix(obj, matrix: np.ndarray) -> int:
    """Bake the 4x4 ``matrix`` into the object's positions, rotations, scales and SH bands (as
    `GaussianScene.transformed` moves them); returns the number of splats. One copy of the
    splats is held in numpy and moved block by block in place, so the transform's float64
    work stays small."""
    scene = local_scene(obj)
    for first in range(0, scene.num_gaussians, _ROWS_PER_BLOCK):
        rows = slice(first, first + _ROWS_PER_BLOCK)
        moved = scene[rows].transformed(matrix)
        for field in ("means", "scales", "rotations", "sh"):
            getattr(scene, field)[rows] = getattr(moved, field)
    write_fields(obj, scene)
    return scene.num_gaussians



def write_fields(obj, gaussians: GaussianScene) -> None:
    """Overwrite the object's positions, scales, rotations and SH bands 1..K-1 with the scene's."""
    data = obj.data
    native = is_native_splat_object(obj)
    columns = {"position": gaussians.means, ("scale" if native else names.SCALE): gaussians.scales,
               ("rotation" if native else names.ROTATION): gaussians.rotations}
    for k, name in enumerate(_sh_attribute_names(obj)):
        columns[name] = gaussians.sh[:, k + 1]
    for name, values in columns.items():
        write_values(data.attributes[name], np.asarray(values, dtype=np.float32))
    data.update_tag() if native else data.update()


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
           "mark_points", "point_count", "sh_degree", "write_fields"]
