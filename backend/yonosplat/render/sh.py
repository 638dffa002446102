"""Real spherical harmonics up to degree 3 in the 3DGS sign convention.

The constants are the normalisation factors of the real SH basis; the sign pattern
(-y, +z, -x for degree 1, ...) is the one used by 3DGS and gsplat, so coefficients
trained with those tools give the same colours here.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..io.rotations import SH_C0  # the one definition of the SH constants
_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_C3 = (
    -0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
    -0.4570457994644658, 1.445305721320277, -0.5900435899266435,
)


def num_sh_coeffs(degree: int) -> int:
    return (degree + 1) ** 2


def sh_basis(dirs: Tensor, degree: int) -> Tensor:
    """(..., 3) unit directions -> (..., (degree+1)^2) basis values."""
    if not 0 <= degree <= 3:
        raise ValueError(f"sh_degree must be 0, 1, 2 or 3, got {degree}")
    x, y, z = dirs.unbind(-1)
    terms = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        terms += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        terms += [
            _C2[0] * x * y,
            _C2[1] * y * z,
            _C2[2] * (2 * zz - xx - yy),
            _C2[3] * x * z,
            _C2[4] * (xx - yy),
        ]
    if degree >= 3:
        terms += [
            _C3[0] * y * (3 * xx - yy),
            _C3[1] * x * y * z,
            _C3[2] * y * (4 * zz - xx - yy),
            _C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            _C3[4] * x * (4 * zz - xx - yy),
            _C3[5] * z * (xx - yy),
            _C3[6] * x * (xx - 3 * yy),
        ]
    return torch.stack(terms, dim=-1)


def evaluate_sh(coeffs: Tensor, dirs: Tensor, degree: int) -> Tensor:
    """Colour from SH: coeffs (..., K, 3) with K >= (degree+1)^2, dirs (..., 3) (any length).

    Returns SH + 0.5 clamped at 0, as 3DGS and gsplat do.
    """
    unit = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    basis = sh_basis(unit, degree)
    used = coeffs[..., : basis.shape[-1], :]
    return ((basis[..., None] * used).sum(-2) + 0.5).clamp_min(0.0)
