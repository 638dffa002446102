"""Blender's native Gaussian splats (5.3 and later): a point cloud of type GAUSSIAN_SPLAT.

The object carries exactly the attributes that Blender's own PLY importer writes, so
Blender's renderers, its SPZ/PLY importers and this add-on all agree on one layout:

- ``position`` FLOAT_VECTOR: the mean;
- ``radiance:base`` FLOAT4: SH band 0 (f_dc, as stored, not a colour) and the opacity in [0, 1];
- ``scale`` FLOAT_VECTOR: standard deviations; ``rotation`` QUATERNION: unit wxyz;
- ``radiance:sh_k`` FLOAT_VECTOR for k = 0 .. K-2: SH coefficient k+1 per RGB channel.
"""

from __future__ import annotations

import bpy
import numpy as np
from yonosplat.core import GaussianScene
from yonosplat.errors import InputError

from .attributes import read_named, read_sh_bands, write_named
from .build import checked_arrays, sh_by_coefficient

SPLAT_TYPE = "GAUSSIAN_SPLAT"
BASE = "radiance:base"
SH_PREFIX = "radiance:sh_"


def native_splats_available() -> bool:
    """Whether this Blender has native Gaussian splats (point cloud type GAUSSIAN_SPLAT)."""
    prop = bpy.types.PointCloud.bl_rna.properties.get("type")
    return prop is not None and SPLAT_TYPE in prop.enum_items.keys()


def require_native_splats() -> None:
    if not native_splats_available():
        raise InputError(f"Blender {bpy.app.version_string} has no native Gaussian splats (they came with 5.3); "
                         f"choose the splat style 'Geometry Nodes'")


def is_native_splat_object(obj) -> bool:
    return (obj is not None and obj.type == "POINTCLOUD"
            and getattr(obj.data, "type", None) == SPLAT_TYPE)


def build_native_splat_object(name: str, collection: bpy.types.Collection, gaussians: GaussianScene) -> bpy.types.Object:
    """A new GAUSSIAN_SPLAT point cloud object in ``collection`` holding the scene's Gaussians."""
    require_native_splats()
    arrays = checked_arrays(gaussians)
    count, num_coefficients = arrays["sh"].shape[:2]
    rotations = arrays["rotations"] / np.maximum(np.linalg.norm(arrays["rotations"], axis=1, keepdims=True), 1e-12)
    base = np.concatenate([arrays["sh"][:, 0], arrays["opacities"][:, None]], axis=1)

    cloud = bpy.data.pointclouds.new(name)
    cloud.type = SPLAT_TYPE
    cloud.resize(count)
    write_named(cloud, "position", "FLOAT_VECTOR", arrays["means"])
    write_named(cloud, BASE, "FLOAT4", base)
    write_named(cloud, "scale", "FLOAT_VECTOR", arrays["scales"])
    write_named(cloud, "rotation", "QUATERNION", rotations)
    by_coefficient = sh_by_coefficient(arrays["sh"])
    for k in range(num_coefficients - 1):
        write_named(cloud, f"{SH_PREFIX}{k}", "FLOAT_VECTOR", by_coefficient[k + 1])
    cloud.update_tag()
    obj = bpy.data.objects.new(name, cloud)
    collection.objects.link(obj)
    return obj


def native_object_to_local_scene(obj: bpy.types.Object) -> GaussianScene:
    """The Gaussians of a GAUSSIAN_SPLAT object, in object space."""
    return GaussianScene(**{field: read_native_field(obj, field) for field in GaussianScene.PER_GAUSSIAN})


def read_native_field(obj: bpy.types.Object, field: str) -> np.ndarray:
    """One field of `GaussianScene` (a name in its PER_GAUSSIAN) of a GAUSSIAN_SPLAT object."""
    cloud = obj.data
    count = len(cloud.points)
    if field == "means":
        return read_named(cloud, "position", count, 3)
    if field in ("scales", "rotations"):
        return read_named(cloud, field[:-1], count, 4 if field == "rotations" else 3)
    base = read_named(cloud, BASE, count, 4)  # band 0 and the opacity
    if field == "opacities":
        return base[:, 3].copy()
    rest = []
    while f"{SH_PREFIX}{len(rest)}" in cloud.attributes:
        rest.append(f"{SH_PREFIX}{len(rest)}")
    if len(rest) + 1 not in (1, 4, 9, 16):
        raise InputError(f"splat object {obj.name!r} has {len(rest)} '{SH_PREFIX}*' attributes; "
                         f"3, 8 or 15 (SH degree 1-3) or none were expected")
    return read_sh_bands(cloud, rest, count, base[:, :3])