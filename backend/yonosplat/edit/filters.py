"""Filters that answer which splats of a `GaussianScene` to keep, as a boolean mask.

A mask, not a new scene: Blender previews it before anything is removed, and callers
index every field once (``scene[mask]``) however many filters ran before.

The NaN, value, box and sphere filters keep exactly what PlayCanvas splat-transform keeps
for the same parameters (tests/test_cleanup.py compares the two). Its rules:
- values are compared in float64 against a float64 threshold, never rounded to float32;
- a box keeps its faces (min <= x <= max), a sphere does not (distance^2 < radius^2);
- ``opacity``, ``scale_i`` and ``f_dc_i`` thresholds are in the units a user sees
  (opacity in (0, 1), standard deviations, colour in [0, 1]); the ``_raw`` names compare
  the values a 3DGS PLY stores (logit, log, SH band 0).
Our scenes hold activated opacities and scales, so those two are compared in activated
units (the same order, as both maps are increasing); a value within float32 rounding of
the threshold is the only place the two tools could disagree.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..core import GaussianScene
from ..core.sh import SH_C0, num_sh_coeffs
from ..errors import InputError

COMPARATORS = {"lt": np.less, "lte": np.less_equal, "gt": np.greater, "gte": np.greater_equal, "eq": np.equal,
               "neq": np.not_equal}
_AXES = {"x": 0, "y": 1, "z": 2}


def finite_mask(scene: GaussianScene) -> np.ndarray:
    """Keep splats whose every value is finite and whose rotation is not the zero quaternion
    (it cannot be normalised: such a splat cannot be drawn)."""
    count = scene.num_gaussians
    keep = _rows_finite(scene.means) & _rows_finite(scene.scales) & _rows_finite(scene.sh.reshape(count, -1))
    keep &= _rows_finite(np.reshape(scene.opacities, (count, 1))) & _rows_finite(scene.rotations)
    keep &= (scene.rotations != 0).any(axis=1)
    for values in scene.extra.values():
        if np.asarray(values).dtype.kind == "f":
            keep &= np.isfinite(values)
    return keep


def _rows_finite(values: np.ndarray) -> np.ndarray:
    """Which rows of a 2D array hold only finite numbers: a row sum is NaN or infinite when any
    entry is; the few rows whose sum only overflowed are checked entry by entry."""
    values = np.asarray(values)
    with np.errstate(over="ignore", invalid="ignore"):
        keep = np.isfinite(np.add.reduce(values, axis=1))
    suspect = np.flatnonzero(~keep)
    keep[suspect] = np.isfinite(values[suspect]).all(axis=1)
    return keep


def value_mask(scene: GaussianScene, name: str, comparator: str, value: float) -> np.ndarray:
    """Keep splats where ``name comparator value`` holds; ``comparator`` is one of COMPARATORS.

    Names as in a 3DGS PLY: x y z, opacity, scale_0..2, f_dc_0..2, f_rest_k, rot_0..3, the
    ``_raw`` forms of opacity, scale_i and f_dc_i, and any extra property of the file.
    """
    compare = COMPARATORS.get(comparator)
    if compare is None:
        raise InputError(f"value filter: unknown comparison {comparator!r}; use one of {', '.join(COMPARATORS)}")
    values, threshold = _column_and_threshold(scene, name, float(value))
    with np.errstate(invalid="ignore"):
        return compare(values, threshold)


def _column_and_threshold(scene: GaussianScene, name: str, value: float):
    """The named per-splat values in float64, and ``value`` in the same units."""
    def floats(array):
        return np.asarray(array, dtype=np.float64)

    if name in _AXES:
        return floats(scene.means[:, _AXES[name]]), value
    if name in ("opacity", "opacity_raw"):
        opacities = floats(scene.opacities).reshape(-1)
        if name == "opacity_raw":
            with np.errstate(divide="ignore"):
                return np.log(opacities) - np.log1p(-opacities), value
        if not 0.0 < value < 1.0:
            raise InputError(f"value filter: an opacity threshold must lie strictly between 0 and 1, got {value:g}")
        return opacities, value
    base, raw = (name[:-4], True) if name.endswith("_raw") else (name, False)
    axis = base[-1]
    if base in ("scale_0", "scale_1", "scale_2"):
        scales = floats(scene.scales[:, int(axis)])
        if raw:
            with np.errstate(divide="ignore"):
                return np.log(scales), value
        if not value > 0:
            raise InputError(f"value filter: a scale threshold is a standard deviation and must be > 0, got {value:g}")
        return scales, value
    if base in ("f_dc_0", "f_dc_1", "f_dc_2"):
        return floats(scene.sh[:, 0, int(axis)]), value if raw else (value - 0.5) / SH_C0
    if name in ("rot_0", "rot_1", "rot_2", "rot_3"):
        return floats(scene.rotations[:, int(axis)]), value
    rest_per_channel = scene.sh.shape[1] - 1
    if name.startswith("f_rest_") and name[7:].isdigit() and int(name[7:]) < 3 * rest_per_channel:
        channel, coefficient = divmod(int(name[7:]), rest_per_channel)  # PLY order: channel-major
        return floats(scene.sh[:, 1 + coefficient, channel]), value
    if name in scene.extra:
        return floats(scene.extra[name]), value
    known = ["x", "y", "z", "opacity", "scale_0..2", "f_dc_0..2", "rot_0..3"]
    if rest_per_channel:
        known.append(f"f_rest_0..{3 * rest_per_channel - 1}")
    raise InputError(f"value filter: no value named {name!r}; use one of {', '.join(known + sorted(scene.extra))} "
                     f"(opacity, scale_i and f_dc_i also as _raw)")


def in_box_mask(scene: GaussianScene, low, high, world_to_box=None) -> np.ndarray:
    """Keep splats whose centre lies in the box [low, high] (faces included).

    ``world_to_box``: an optional 4x4 matrix taking the scene's positions into the box's own
    frame first (a rotated or scaled box, such as a Blender empty).
    """
    low, high = _vector(low, "box minimum"), _vector(high, "box maximum")
    if not (high > low).all():
        raise InputError(f"box filter: the box from {_text(low)} to {_text(high)} has no volume; each maximum must "
                         f"exceed its minimum")
    points = _points(scene, world_to_box)
    keep = (points[:, 0] >= low[0]) & (points[:, 0] <= high[0])
    for axis in (1, 2):
        keep &= (points[:, axis] >= low[axis]) & (points[:, axis] <= high[axis])
    return keep


def in_sphere_mask(scene: GaussianScene, centre, radius: float, world_to_sphere=None) -> np.ndarray:
    """Keep splats whose centre is closer than ``radius`` to ``centre`` (the surface excluded);
    ``world_to_sphere`` as ``world_to_box`` of `in_box_mask`."""
    centre = _vector(centre, "sphere centre")
    if not (np.isfinite(radius) and radius > 0):
        raise InputError(f"sphere filter: the radius must be a positive number, got {radius:g}")
    points = _points(scene, world_to_sphere)
    dx, dy, dz = (points[:, axis] - centre[axis] for axis in range(3))
    return dx * dx + dy * dy + dz * dz < float(radius) * float(radius)


def _points(scene: GaussianScene, world_to_frame) -> np.ndarray:
    points = np.asarray(scene.means, dtype=np.float64)
    if world_to_frame is None:
        return points
    matrix = np.asarray(world_to_frame, dtype=np.float64)
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def _vector(values, what: str) -> np.ndarray:
    vector = np.asarray(values, dtype=np.float64).reshape(-1)
    if vector.shape != (3,) or not np.isfinite(vector).all():
        raise InputError(f"the {what} must be three finite numbers (x, y, z), got {values!r}")
    return vector


def _text(vector) -> str:
    return "(" + ", ".join(f"{v:g}" for v in vector) + ")"


def size_mask(scene: GaussianScene, max_size: float | None = None, largest_percent: float | None = None) -> np.ndarray:
    """Keep splats whose largest standard deviation is at most ``max_size``, or all but the
    ``largest_percent`` % largest (by that same size). Give exactly one of the two."""
    if (max_size is None) == (largest_percent is None):
        raise InputError("size filter: give either a largest size or a percentage of the largest splats to remove")
    size = np.asarray(scene.scales).max(axis=1)
    if max_size is not None:
        if not max_size > 0:
            raise InputError(f"size filter: the largest size to keep must be > 0, got {max_size:g}")
        return size <= max_size
    if not 0 <= largest_percent <= 100:
        raise InputError(f"size filter: the percentage of splats to remove must lie in [0, 100], got {largest_percent:g}")
    remove = int(round(len(size) * largest_percent / 100.0))
    keep = np.ones(len(size), dtype=bool)
    if remove:
        keep[np.argpartition(size, len(size) - remove)[len(size) - remove:]] = False
    return keep


def decimate_mask(scene: GaussianScene, count: int | None = None, percent: float | None = None) -> np.ndarray:
    """Keep the ``count`` (or ``percent`` %) most important splats; drop the rest.

    Importance is opacity times the area of the splat's largest cross-section (the product
    of its two largest standard deviations): roughly how much of the images it covers.
    Dropping keeps every surviving splat exactly as it was (colours, SH, shapes), takes one
    partial sort, and hits the count exactly; merging neighbours (what splat-transform does)
    covers holes better at strong reductions but invents new, blurrier splats.
    """
    total = scene.num_gaussians
    if (count is None) == (percent is None):
        raise InputError("decimate: give either a number of splats to keep or a percentage")
    if percent is not None:
        if not 0 <= percent <= 100:
            raise InputError(f"decimate: the percentage to keep must lie in [0, 100], got {percent:g}")
        count = int(round(total * percent / 100.0))
    count = int(count)
    if count < 0:
        raise InputError(f"decimate: the number of splats to keep must be >= 0, got {count}")
    keep = np.zeros(total, dtype=bool)
    if count >= total:
        keep[:] = True
    elif count > 0:
        scales = np.sort(np.asarray(scene.scales, dtype=np.float32), axis=1)
        importance = np.asarray(scene.opacities, dtype=np.float32).reshape(-1) * scales[:, 1] * scales[:, 2]
        keep[np.argpartition(-importance, count - 1)[:count]] = True
    return keep


def reduce_sh_degree(scene: GaussianScene, degree: int) -> GaussianScene:
    """The scene with its SH bands above ``degree`` dropped (band 0, the view-independent colour, stays)."""
    if not 0 <= degree <= scene.sh_degree:
        raise InputError(f"SH degree {degree} is not available: these splats have SH degree {scene.sh_degree}; "
                         f"choose 0 to {scene.sh_degree}")
    if degree == scene.sh_degree:
        return scene
    return dataclasses.replace(scene, sh=scene.sh[:, :num_sh_coeffs(degree)])
