"""Real spherical harmonics up to degree 3 in the 3DGS basis and sign convention, for numpy and torch.

The sign pattern (-y, +z, -x for degree 1, ...) is the one used by 3DGS and gsplat, so
coefficients trained with those tools give the same colours here. A Gaussian's colour
towards direction d is sum_k sh[k] * Y_k(d) + 0.5, clamped at 0; its base colour (band
0 alone) is SH_C0 * sh[0] + 0.5.
"""

from __future__ import annotations

import numpy as np

from .arrays import namespace

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


def num_sh_coeffs(degree: int) -> int:
    return (degree + 1) ** 2


def sh_degree_of(num_coeffs: int) -> int:
    """The degree whose (degree + 1)^2 coefficients these are."""
    return int(round(num_coeffs ** 0.5)) - 1


def rgb_to_sh(rgb):
    """Base colours in [0, 1] -> band-0 coefficients."""
    return (rgb - 0.5) / SH_C0


def sh_to_rgb(sh0):
    """Band-0 coefficients -> base colours (unclamped)."""
    return SH_C0 * sh0 + 0.5


def sh_basis(dirs, degree: int):
    """(..., 3) unit directions -> (..., (degree+1)^2) basis values."""
    if not 0 <= degree <= 3:
        raise ValueError(f"sh_degree must be 0, 1, 2 or 3, got {degree}")
    xp = namespace(dirs)
    x, y, z = xp.moveaxis(dirs, -1, 0)  # for tensors an unbind, whose backward is one stack (not 3 fills)
    terms = [xp.full_like(x, SH_C0)]
    if degree >= 1:
        terms += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        terms += [SH_C2[0] * x * y, SH_C2[1] * y * z, SH_C2[2] * (2 * zz - xx - yy), SH_C2[3] * x * z,
                  SH_C2[4] * (xx - yy)]
    if degree >= 3:
        terms += [SH_C3[0] * y * (3 * xx - yy), SH_C3[1] * x * y * z, SH_C3[2] * y * (4 * zz - xx - yy),
                  SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy), SH_C3[4] * x * (4 * zz - xx - yy),
                  SH_C3[5] * z * (xx - yy), SH_C3[6] * x * (xx - 3 * yy)]
    return xp.stack(terms, -1)


def evaluate_sh(coeffs, dirs, degree: int):
    """Colour from SH: coeffs (..., K, 3) with K >= (degree+1)^2, dirs (..., 3) (any length).

    Returns SH + 0.5 clamped at 0, as 3DGS and gsplat do.
    """
    xp = namespace(coeffs)
    if degree == 0:  # the same colour in every direction
        rgb = xp.clip(sh_to_rgb(coeffs[..., 0, :]), 0.0, None)
        return xp.broadcast_to(rgb, tuple(dirs.shape[:-1]) + tuple(rgb.shape[-1:]))
    unit = dirs / xp.clip(xp.sqrt((dirs * dirs).sum(-1, keepdims=True)), 1e-12, None)
    basis = sh_basis(unit, degree)
    used = coeffs[..., : basis.shape[-1], :]
    return xp.clip((basis[..., None] * used).sum(-2) + 0.5, 0.0, None)


# ---------------------------------------------------------------------------------------
# numpy only: SH bands turned with the Gaussians (file formats, Blender's export)
# ---------------------------------------------------------------------------------------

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
    degree = sh_degree_of(sh.shape[1])
    if degree == 0:
        return sh.copy()
    out = sh.astype(np.float64)
    for band, matrix in enumerate(sh_band_rotations(rotation, degree), start=1):
        columns = slice(band * band, (band + 1) * (band + 1))
        out[:, columns] = np.einsum("jk,nkc->njc", matrix, out[:, columns])
    return out.astype(sh.dtype)
