"""Intrinsic conditioning embedding (ICE): each pixel's viewing-ray direction, from the
normalised intrinsics, encoded with real spherical harmonics."""

from __future__ import annotations

import math

import torch
from torch import Tensor


def pixel_rays(K_norm: Tensor, height: int, width: int) -> Tensor:
    """Unit camera-frame ray directions through pixel centres: (..., H, W, 3) for (..., 3, 3) normalised K."""
    device, dtype = K_norm.device, K_norm.dtype
    u = (torch.arange(width, device=device, dtype=dtype) + 0.5) / width
    v = (torch.arange(height, device=device, dtype=dtype) + 0.5) / height
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    pixels = torch.stack([uu, vv, torch.ones_like(uu)], dim=-1)  # (H, W, 3)
    K_inv = torch.linalg.inv(K_norm)[..., None, None, :, :]
    rays = (K_inv @ pixels[..., None])[..., 0]
    return rays / rays.norm(dim=-1, keepdim=True)


def _legendre_table(z: Tensor, degree: int) -> dict[tuple[int, int], Tensor]:
    """Associated Legendre P_l^m(z) for 0 <= m <= l <= degree, with the Condon-Shortley phase."""
    table: dict[tuple[int, int], Tensor] = {(0, 0): torch.ones_like(z)}
    sin_theta = (1 - z * z).clamp_min(0).sqrt()
    for m in range(1, degree + 1):
        table[(m, m)] = -(2 * m - 1) * sin_theta * table[(m - 1, m - 1)]
    for m in range(0, degree):
        table[(m + 1, m)] = (2 * m + 1) * z * table[(m, m)]
    for m in range(0, degree + 1):
        for l in range(m + 2, degree + 1):
            table[(l, m)] = ((2 * l - 1) * z * table[(l - 1, m)] - (l + m - 1) * table[(l - 2, m)]) / (l - m)
    return table


def real_spherical_harmonics(directions: Tensor, degree: int) -> Tensor:
    """Real SH of unit vectors up to `degree`: (..., 3) -> (..., (degree+1)^2).

    Index l*(l+1)+m holds Y_l^m; positive m use cos(m*phi), negative m sin(|m|*phi), with the
    Condon-Shortley phase kept (so Y_1^{-1} is proportional to -y, as in the released model).
    """
    x, y, z = directions.unbind(-1)
    legendre = _legendre_table(z, degree)
    phi = torch.atan2(y, x)
    out = []
    for l in range(degree + 1):
        for m in range(-l, l + 1):
            am = abs(m)
            norm = math.sqrt((2 * l + 1) / (4 * math.pi) * math.factorial(l - am) / math.factorial(l + am))
            if m == 0:
                out.append(norm * legendre[(l, 0)])
            elif m > 0:
                out.append(math.sqrt(2) * norm * legendre[(l, am)] * torch.cos(am * phi))
            else:
                out.append(math.sqrt(2) * norm * legendre[(l, am)] * torch.sin(am * phi))
    return torch.stack(out, dim=-1)


def intrinsic_embedding(K_norm: Tensor, height: int, width: int, degree: int) -> Tensor:
    """(B, 3, 3) normalised K -> (B, (degree+1)^2, H, W) ray-direction harmonics."""
    harmonics = real_spherical_harmonics(pixel_rays(K_norm.float(), height, width), degree)
    return harmonics.permute(0, 3, 1, 2)
