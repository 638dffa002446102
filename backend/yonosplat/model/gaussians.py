"""Aggregate per-view local Gaussians into one world-space scene."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from ..geometry import build_covariance, matrix_to_quat, quat_to_matrix
from .network import NetworkOutput


@dataclass
class Gaussians:
    """World-space Gaussians, N = V*H*W in view-major, row-major pixel order."""

    means: Tensor  # (B, N, 3)
    covariances: Tensor  # (B, N, 3, 3)
    rotations: Tensor  # (B, N, 4) wxyz, world frame
    scales: Tensor  # (B, N, 3)
    opacities: Tensor  # (B, N)
    sh: Tensor  # (B, N, K, 3)


def to_world(out: NetworkOutput, c2w: Tensor) -> Gaussians:
    """Place each view's local Gaussians with its camera-to-world pose (B, V, 4, 4)."""
    b, v, n, _ = out.local_means.shape
    rot = c2w[:, :, None, :3, :3]  # (B, V, 1, 3, 3)
    means = (rot @ out.local_means[..., None])[..., 0] + c2w[:, :, None, :3, 3]
    local_cov = build_covariance(out.scales, out.rotations)
    covariances = rot @ local_cov @ rot.transpose(-1, -2)
    world_rot = matrix_to_quat(rot @ quat_to_matrix(out.rotations))
    return Gaussians(
        means=means.reshape(b, v * n, 3),
        covariances=covariances.reshape(b, v * n, 3, 3),
        rotations=world_rot.reshape(b, v * n, 4),
        scales=out.scales.reshape(b, v * n, 3),
        opacities=out.opacities.reshape(b, v * n),
        sh=out.sh.reshape(b, v * n, *out.sh.shape[-2:]),
    )
