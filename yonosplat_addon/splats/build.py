"""Create the Gaussian splat object: a face-less mesh with one vertex per Gaussian and
the Gaussian's parameters as point attributes, drawn by the splat node tree.

All data goes in with `foreach_set` on flat float32 arrays; `from_pydata` and Python
loops are far slower on a million points (benchmarks/bench_addon.py).
"""

from __future__ import annotations

import bpy
import numpy as np
from yonosplat.core import GaussianScene
from yonosplat.errors import InputError

from . import names
from .inputs import input_data_path, set_input
from .material import get_or_build_material
from .nodes import get_or_build_node_group


def build_splat_object(name: str, collection: bpy.types.Collection, gaussians: GaussianScene,
                       preview_density: float = 0.2) -> bpy.types.Object:
    """A new object in ``collection`` holding the scene's Gaussians at their positions, identity matrix.

    preview_density: fraction of splats drawn in the viewport (renders draw all of them).
    """
    arrays = checked_arrays(gaussians)
    if not 0.0 <= float(preview_density) <= 1.0:
        raise InputError(f"preview_density must lie in [0, 1], got {preview_density}")
    count = arrays["means"].shape[0]
    num_coefficients = arrays["sh"].shape[1]

    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(count)
    # Through the position attribute: much faster than vertices.foreach_set("co").
    mesh.attributes["position"].data.foreach_set("vector", arrays["means"].ravel())
    _add_attribute(mesh, names.SCALE, "FLOAT_VECTOR", "vector", arrays["scales"])
    _add_attribute(mesh, names.ROTATION, "QUATERNION", "value", arrays["rotations"])
    _add_attribute(mesh, names.OPACITY, "FLOAT", "value", arrays["opacities"])
    by_coefficient = sh_by_coefficient(arrays["sh"])
    _add_attribute(mesh, names.SH_DC, "FLOAT_VECTOR", "vector", by_coefficient[0])
    for k in range(num_coefficients - 1):
        _add_attribute(mesh, names.sh_rest_name(k), "FLOAT_VECTOR", "vector", by_coefficient[k + 1])
    mesh.update()

    obj = bpy.data.objects.new(name, mesh)
    obj[names.MARKER_PROPERTY] = 1
    obj[names.SH_DEGREE_PROPERTY] = int(round(np.sqrt(num_coefficients))) - 1
    collection.objects.link(obj)
    add_splat_modifier(obj, preview_density)
    return obj


def add_splat_modifier(obj: bpy.types.Object, preview_density: float = 0.2) -> bpy.types.NodesModifier:
    """Attach the splat node tree; its render resolution follows the scene through drivers."""
    material = get_or_build_material()
    node_group = get_or_build_node_group(material)
    modifier = obj.modifiers.new(names.MODIFIER_NAME, "NODES")
    modifier.node_group = node_group
    set_input(modifier, "Preview Density", float(preview_density))
    set_input(modifier, "SH Degree", int(obj.get(names.SH_DEGREE_PROPERTY, 0)))
    if obj.data.materials.get(material.name) is None:
        obj.data.materials.append(material)  # so the material shows in the object's slots
    scene = bpy.context.scene
    _drive_resolution(obj, modifier, scene)
    return modifier


def _drive_resolution(obj, modifier, scene) -> None:
    """Drive Resolution X/Y from the scene's render size (a simple expression: no Python
    evaluation needed, so it also works with auto-run scripts disabled)."""
    for axis in ("x", "y"):
        name = f"Resolution {axis.upper()}"
        set_input(modifier, name, int(getattr(scene.render, f"resolution_{axis}")
                                      * scene.render.resolution_percentage / 100))
        fcurve = obj.driver_add(input_data_path(modifier, name))
        driver = fcurve.driver
        driver.type = "SCRIPTED"
        for variable_name, path in (("size", f"render.resolution_{axis}"), ("percent", "render.resolution_percentage")):
            variable = driver.variables.new()
            variable.name = variable_name
            variable.type = "SINGLE_PROP"
            variable.targets[0].id_type = "SCENE"
            variable.targets[0].id = scene
            variable.targets[0].data_path = path
        driver.expression = "size * percent / 100"


def sh_by_coefficient(sh: np.ndarray, rows_per_block: int = 4096) -> np.ndarray:
    """(N, K, 3) -> (K, N, 3) float32, so that each coefficient's (N, 3) block is contiguous.

    Moved as 12-byte RGB items in blocks of rows that stay in cache: a plain numpy
    transpose gathers across the whole array for every coefficient and misses the cache.
    """
    sh = np.ascontiguousarray(sh, dtype=np.float32)
    count, coefficients = sh.shape[:2]
    items = sh.view(np.dtype((np.void, 12))).reshape(count, coefficients)
    out = np.empty((coefficients, count), dtype=items.dtype)
    for start in range(0, count, rows_per_block):
        out[:, start:start + rows_per_block] = items[start:start + rows_per_block].T
    return out.view(np.float32).reshape(coefficients, count, 3)


def _add_attribute(mesh, name: str, data_type: str, field: str, values: np.ndarray) -> None:
    attribute = mesh.attributes.new(name, data_type, "POINT")
    attribute.data.foreach_set(field, np.ascontiguousarray(values, dtype=np.float32).ravel())


def checked_arrays(gaussians: GaussianScene) -> dict:
    """The scene's fields as float32 arrays of consistent shapes, or an InputError that says which is wrong."""
    flat = gaussians.to_numpy()
    arrays = {name: getattr(flat, name) for name in GaussianScene.PER_GAUSSIAN}
    arrays["opacities"] = arrays["opacities"].reshape(-1)
    count = arrays["means"].shape[0] if arrays["means"].ndim == 2 else -1
    expected = {"means": (count, 3), "scales": (count, 3), "rotations": (count, 4), "opacities": (count,)}
    for key, shape in expected.items():
        if arrays[key].shape != shape or count < 0:
            raise InputError(f"splat {key} must have shape {shape} (N = number of means), got {arrays[key].shape}")
    k = arrays["sh"].shape[1] if arrays["sh"].ndim == 3 else 0
    if arrays["sh"].shape != (count, k, 3) or k not in (1, 4, 9, 16):
        raise InputError(f"splat sh must be SH coefficients of shape (N, K, 3) with K in 1, 4, 9, 16, got "
                         f"{arrays['sh'].shape}; for plain RGB colours c in [0, 1] pass ((c - 0.5) / 0.28209479)[:, None]")
    if count == 0:
        raise InputError("there are no Gaussians to build a splat object from (N = 0); "
                         "lower the pruning threshold or check the input images")
    for key, values in arrays.items():
        if not np.isfinite(values).all():
            raise InputError(f"splat {key} contain NaN or infinite values; check the reconstruction")
    if (arrays["scales"] < 0).any():
        raise InputError("splat scales must be standard deviations (>= 0), not log scales")
    if ((arrays["opacities"] < 0) | (arrays["opacities"] > 1)).any():
        raise InputError("splat opacities must lie in [0, 1] (activated), not logits")
    return arrays
