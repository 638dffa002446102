"""Camera pose accuracy: per-pose angular errors and their AUC.

Two protocols:
  * "noposplat" (NoPoSplat, YoNoSplat): every view i > 0 against view 0. The relative
    pose is the one taking view-0 camera coordinates to view-i camera coordinates;
    error = max(rotation geodesic angle, angle between the translation directions
    folded at 90 degrees, since a direction's sign is ambiguous without scale).
    AUC@t is the area under the recall-vs-error curve from 0 to t, divided by t: the
    curve starts at (0, 0), rises to (e_k, k/n) at the k-th smallest error and is held
    at the recall of the last error below t up to t itself.
  * "vggt" (VGGT): every pair i < j with the same relative-pose errors; AUC@t is the
    mean over the integer thresholds 1..t of the fraction of pairs whose error is below
    that threshold (a 1-degree histogram, cumulated).

Poses are (V, 4, 4) camera-to-world matrices (OpenCV axes) as numpy arrays; the errors
do not depend on a global similarity transform applied to both sets.
"""

from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np

from ..core.geometry import rotation_angle_deg

THRESHOLDS = (5, 10, 20)
PROTOCOLS = ("noposplat", "vggt")


def _direction_angle_deg(vec_a: np.ndarray, vec_b: np.ndarray) -> np.ndarray:
    """Angle between translation directions, folded to [0, 90] (a zero vector counts as 90)."""
    norms = np.linalg.norm(vec_a, axis=-1) * np.linalg.norm(vec_b, axis=-1)
    cos = np.sum(vec_a * vec_b, axis=-1) / np.maximum(norms, 1e-12)
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return np.minimum(angle, 180.0 - angle)


def _relative(c2w: np.ndarray, first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Transforms taking camera ``first`` coordinates to camera ``second`` coordinates."""
    return np.linalg.inv(c2w[second]) @ c2w[first]


def _pairs(num_views: int, protocol: str) -> tuple[np.ndarray, np.ndarray]:
    if protocol == "noposplat":
        second = np.arange(1, num_views)
        return np.zeros_like(second), second
    if protocol == "vggt":
        first, second = np.triu_indices(num_views, k=1)
        return first, second
    raise ValueError(f"unknown pose protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")


def pose_errors(pred_c2w, gt_c2w, protocol: str = "noposplat") -> dict[str, np.ndarray]:
    """Rotation, translation-direction and combined (max) errors in degrees, one per pose pair."""
    pred = np.asarray(pred_c2w, dtype=np.float64)
    gt = np.asarray(gt_c2w, dtype=np.float64)
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[1:] != (4, 4):
        raise ValueError(f"pose errors need two (V, 4, 4) pose stacks of one shape, got {pred.shape} and {gt.shape}")
    if pred.shape[0] < 2:
        raise ValueError("pose errors need at least two views")
    first, second = _pairs(pred.shape[0], protocol)
    rel_pred = _relative(pred, first, second)
    rel_gt = _relative(gt, first, second)
    rotation = rotation_angle_deg(rel_pred[:, :3, :3], rel_gt[:, :3, :3])
    translation = _direction_angle_deg(rel_pred[:, :3, 3], rel_gt[:, :3, 3])
    return {"rotation": rotation, "translation": translation, "error": np.maximum(rotation, translation)}


def auc_trapezoid(errors: Iterable[float], thresholds: Sequence[float] = THRESHOLDS) -> dict[float, float]:
    """NoPoSplat's AUC of the recall curve (see the module notes), one value per threshold."""
    errs = np.sort(np.asarray(list(errors), dtype=np.float64))
    if errs.size == 0:
        return {t: float("nan") for t in thresholds}
    x = np.concatenate([[0.0], errs])
    recall = np.arange(errs.size + 1) / errs.size
    result = {}
    for threshold in thresholds:
        below = int(np.searchsorted(x, threshold))  # points with error < threshold, the origin included
        xs = np.concatenate([x[:below], [threshold]])
        ys = np.concatenate([recall[:below], [recall[below - 1]]])
        area = np.sum((xs[1:] - xs[:-1]) * (ys[1:] + ys[:-1]) / 2)
        result[threshold] = float(area / threshold)
    return result


def auc_mean_accuracy(errors: Iterable[float], thresholds: Sequence[int] = THRESHOLDS) -> dict[int, float]:
    """VGGT's AUC: mean of the accuracies at 1, 2, .., t degrees (1-degree histogram bins)."""
    errs = np.asarray(list(errors), dtype=np.float64)
    if errs.size == 0:
        return {t: float("nan") for t in thresholds}
    result = {}
    for threshold in thresholds:
        counts, _ = np.histogram(errs, bins=np.arange(int(threshold) + 1))
        result[threshold] = float(np.mean(np.cumsum(counts) / errs.size))
    return result


def pose_auc(errors: Iterable[float], protocol: str = "noposplat", thresholds: Sequence[int] = THRESHOLDS) -> dict[str, float]:
    """{"auc@5": .., "auc@10": .., "auc@20": ..} as fractions in [0, 1] for the chosen protocol."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown pose protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    compute = auc_trapezoid if protocol == "noposplat" else auc_mean_accuracy
    return {f"auc@{t:g}": value for t, value in compute(errors, thresholds).items()}
