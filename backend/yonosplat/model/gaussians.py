"""Aggregate per-view local Gaussians into one world-space scene."""

from __future__ import annotations

from torch import Tensor

from ..core import GaussianScene
from ..core.geometry import matrix_to_quat, quat_multiply
from .network import NetworkOutput


def to_world(out: NetworkOutput, c2w: Tensor) -> GaussianScene:
    """Place each view's local Gaussians with its camera-to-world pose (B, V, 4, 4).

    Returns a batched torch scene: fields (B, N, ...) with N = V*H*W in view-major,
    row-major pixel order.
    """
    b, v, n, _ = out.local_means.shape
    rot = c2w[:, :, None, :3, :3]  # (B, V, 1, 3, 3)
    means = (rot @ out.local_means[..., None])[..., 0] + c2w[:, :, None, :3, 3]
    turn = matrix_to_quat(c2w[:, :, None, :3, :3])  # (B, V, 1, 4)
    rotations = quat_multiply(turn, out.rotations)
    rotations = rotations / rotations.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return GaussianScene(
        means=means.reshape(b, v * n, 3),
        scales=out.scales.reshape(b, v * n, 3),
        rotations=rotations.reshape(b, v * n, 4),
        opacities=out.opacities.reshape(b, v * n),
        sh=out.sh.reshape(b, v * n, *out.sh.shape[-2:]),
    )
