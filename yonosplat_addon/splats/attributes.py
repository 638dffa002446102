"""Point attributes of a splat mesh or point cloud as numpy arrays, read and written by
their data type (foreach_get / foreach_set): the one place export.py, native.py and
points.py touch attribute values."""

from __future__ import annotations

import numpy as np
from yonosplat.errors import InputError

# attribute data type -> (foreach field, numpy dtype, values per point)
LAYOUTS = {
    "FLOAT": ("value", np.float32, 1), "INT": ("value", np.int32, 1), "INT8": ("value", np.int8, 1),
    "BOOLEAN": ("value", bool, 1), "FLOAT2": ("vector", np.float32, 2), "INT32_2D": ("value", np.int32, 2),
    "FLOAT_VECTOR": ("vector", np.float32, 3), "FLOAT4": ("vector", np.float32, 4),
    "QUATERNION": ("value", np.float32, 4), "FLOAT_COLOR": ("color", np.float32, 4),
    "BYTE_COLOR": ("color", np.float32, 4), "FLOAT4X4": ("value", np.float32, 16),
}


def read_values(attribute, count: int) -> np.ndarray:
    """(count, values per point) array of an attribute, in its own numpy dtype."""
    field, dtype, width = LAYOUTS[attribute.data_type]
    values = np.empty(count * width, dtype=dtype)
    if count:
        attribute.data.foreach_get(field, values)
    return values.reshape(count, width)


def write_values(attribute, values: np.ndarray) -> None:
    attribute.data.foreach_set(LAYOUTS[attribute.data_type][0], np.ascontiguousarray(values).ravel())


def read_named(data, name: str, count: int, width: int) -> np.ndarray:
    """(count, width) float32 values of the point attribute ``name`` of a mesh or point cloud;
    one that is missing or holds another number of values per point is an InputError."""
    if count == 0:  # every point deleted: Blender drops even the position attribute
        return np.zeros((0, width), dtype=np.float32)
    return read_values(checked_attribute(data, name, width), count).astype(np.float32, copy=False)


def checked_attribute(data, name: str, width: int):
    """The point attribute ``name``, which must hold ``width`` numbers per point (else an InputError)."""
    attribute = data.attributes.get(name)
    if (attribute is None or attribute.domain != "POINT"
            or LAYOUTS.get(attribute.data_type, (None, None, None))[2] != width):
        raise InputError(f"{data.name!r} has no {name!r} attribute of {width} number(s) per point; it is not a "
                         "complete Gaussian splat object (import its file again)")
    return attribute


def read_sh_bands(data, rest_names: list[str], count: int, band_zero: np.ndarray) -> np.ndarray:
    """(count, 1 + len(rest_names), 3) SH coefficients: ``band_zero``, then one FLOAT_VECTOR
    attribute per coefficient, filled in place (no list of bands to stack: one copy, not two)."""
    sh = np.empty((count, 1 + len(rest_names), 3), dtype=np.float32)
    sh[:, 0] = band_zero
    for k, name in enumerate(rest_names, start=1):
        sh[:, k] = read_named(data, name, count, 3)
    return sh


def write_named(data, name: str, data_type: str, values: np.ndarray) -> None:
    """Set the point attribute ``name`` (made with ``data_type`` when missing) to float32 ``values``."""
    attribute = data.attributes.get(name) or data.attributes.new(name, data_type, "POINT")
    write_values(attribute, np.asarray(values, dtype=np.float32))
