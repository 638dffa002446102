"""Rotation helpers in numpy for the file formats (which must not need torch).

Same conventions as yonosplat.geometry: quaternions are (w, x, y, z).
"""

from __future__ import annotations

import numpy as np


def quat_to_matrix(quats: np.ndarray, dtype=np.float64) -> np.ndarray:
    """(..., 4) wxyz quaternions (any length) -> (..., 3, 3) rotation matrices, computed in ``dtype``."""
    q = np.asarray(quats, dtype=dtype)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    w, x, y, z = np.moveaxis(q, -1, 0)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return np.stack(rows, axis=-1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit wxyz quaternions with w >= 0.

    Each element uses the best conditioned of the four standard formulas (the one with
    the largest quaternion component), so near-180-degree rotations stay accurate.
    """
    m = np.asarray(rot, dtype=np.float64)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # 4 * component^2 for w, x, y, z.
    mags = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = np.argmax(mags, axis=-1)
    s21, s12 = m[..., 2, 1], m[..., 1, 2]
    s02, s20 = m[..., 0, 2], m[..., 2, 0]
    s10, s01 = m[..., 1, 0], m[..., 0, 1]
    candidates = np.stack([
        np.stack([mags[..., 0], s21 - s12, s02 - s20, s10 - s01], -1),
        np.stack([s21 - s12, mags[..., 1], s10 + s01, s02 + s20], -1),
        np.stack([s02 - s20, s10 + s01, mags[..., 2], s21 + s12], -1),
        np.stack([s10 - s01, s20 + s02, s21 + s12, mags[..., 3]], -1),
    ], axis=-2)
    q = np.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def covariance_to_scale_rotation(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 3, 3) covariances -> standard deviations (..., 3) and wxyz rotations (..., 4)
    with cov = R diag(s^2) R^T. Eigen-decomposition in float64; the eigenvector frame
    is made right-handed so that it is a rotation."""
    c = np.asarray(cov, dtype=np.float64)
    evals, evecs = np.linalg.eigh(0.5 * (c + np.swapaxes(c, -1, -2)))
    flip = np.linalg.det(evecs) < 0
    evecs[flip, :, 2] *= -1
    return np.sqrt(np.maximum(evals, 0.0)), matrix_to_quat(evecs)
