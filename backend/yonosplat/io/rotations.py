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


def quat_left_matrix(q: np.ndarray) -> np.ndarray:
    """The 4x4 matrix L with L @ p = q * p (Hamilton product, wxyz) for any quaternion p."""
    w, x, y, z = q
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


# Real spherical harmonics in the 3DGS basis and sign convention (-y, +z, -x, ...).
SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


def sh_basis(directions: np.ndarray, degree: int) -> np.ndarray:
    """(N, 3) unit directions -> (N, (degree+1)^2) basis values, degree <= 3."""
    x, y, z = np.asarray(directions, dtype=np.float64).T
    xx, yy, zz = x * x, y * y, z * z
    basis = [np.full_like(x, SH_C0)]
    if degree >= 1:
        basis += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        basis += [SH_C2[0] * x * y, SH_C2[1] * y * z, SH_C2[2] * (2 * zz - xx - yy), SH_C2[3] * x * z,
                  SH_C2[4] * (xx - yy)]
    if degree >= 3:
        basis += [SH_C3[0] * y * (3 * xx - yy), SH_C3[1] * x * y * z, SH_C3[2] * y * (4 * zz - xx - yy),
                  SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy), SH_C3[4] * x * (4 * zz - xx - yy),
                  SH_C3[5] * z * (xx - yy), SH_C3[6] * x * (xx - 3 * yy)]
    return np.stack(basis, -1)


def _sphere_directions(count: int = 64) -> np.ndarray:
    """Evenly spread unit vectors (a Fibonacci lattice): enough to pin down any band <= 3."""
    i = np.arange(count) + 0.5
    z = 1 - 2 * i / count
    angle = np.pi * (1 + 5 ** 0.5) * i
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(angle), r * np.sin(angle), z], -1)


def sh_band_rotations(rotation: np.ndarray, degree: int) -> list[np.ndarray]:
    """For an orthogonal 3x3 ``rotation`` (mirrors allowed), one matrix T_l per band l = 1..degree
    such that coefficients c of a colour f(d) become T_l @ c for the turned colour f(R^T d).

    Each band is closed under rotations, so T_l is found exactly from samples:
    Y_l(R^T d) = T_l^T Y_l(d) at 64 spread directions, solved by least squares.
    """
    directions = _sphere_directions()
    basis = sh_basis(directions, degree)
    turned = sh_basis(directions @ np.asarray(rotation, dtype=np.float64), degree)  # rows R^T d
    matrices = []
    for band in range(1, degree + 1):
        columns = slice(band * band, (band + 1) * (band + 1))
        solution, *_ = np.linalg.lstsq(basis[:, columns], turned[:, columns], rcond=None)
        matrices.append(solution)
    return matrices


def rotate_sh(sh: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(N, K, 3) SH coefficients of Gaussians turned by the orthogonal 3x3 ``rotation``.

    The view-dependent colour moves with the Gaussians: what the turned Gaussian shows
    towards R d is what the original showed towards d. Band 0 does not change.
    """
    sh = np.asarray(sh)
    degree = int(round(np.sqrt(sh.shape[1]))) - 1
    if degree == 0:
        return sh.copy()
    out = sh.astype(np.float64)
    for band, matrix in enumerate(sh_band_rotations(rotation, degree), start=1):
        columns = slice(band * band, (band + 1) * (band + 1))
        out[:, columns] = np.einsum("jk,nkc->njc", matrix, out[:, columns])
    return out.astype(sh.dtype)


def orthogonal_part(linear: np.ndarray) -> np.ndarray:
    """The orthogonal factor U of the polar decomposition linear = U P (the nearest rotation or mirror)."""
    u, _, vt = np.linalg.svd(np.asarray(linear, dtype=np.float64))
    return u @ vt
