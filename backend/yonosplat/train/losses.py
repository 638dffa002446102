"""The training losses of the YoNoSplat recipe, on plain tensors.

Weights (FACTS.md, "Training recipe"): MSE 1.0, LPIPS 0.05 (only when real VGG weights are
available), opacity 0.01, intrinsics 0.5, pose 0.1 with translation weighted 100 inside.
Every loss is computed in float32, whatever autocast did to its inputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from ..geometry import invert_rigid


@dataclass(frozen=True)
class LossWeights:
    mse: float = 1.0
    lpips: float = 0.05
    opacity: float = 0.01
    intrinsics: float = 0.5
    pose: float = 0.1
    pose_translation: float = 100.0  # alpha inside the pose loss
    huber_delta: float = 0.1


def mse_loss(rendered: Tensor, target: Tensor) -> Tensor:
    """Mean squared error between rendered and ground-truth images (any matching shape)."""
    return F.mse_loss(rendered.float(), target.float())


def opacity_loss(opacities: Tensor) -> Tensor:
    """Mean opacity: a mild push towards fewer, more decisive Gaussians."""
    return opacities.float().mean()


def intrinsics_loss(pred_focal: Tensor, gt_intrinsics: Tensor) -> Tensor:
    """MSE of predicted normalised focal (..., 2) against (fx/W, fy/H) of normalised K (..., 3, 3)."""
    gt_focal = torch.stack([gt_intrinsics[..., 0, 0], gt_intrinsics[..., 1, 1]], dim=-1)
    return F.mse_loss(pred_focal.float(), gt_focal.float())


def relative_poses(c2w: Tensor) -> Tensor:
    """(B, V, 4, 4) camera-to-world -> (B, V*(V-1), 4, 4) poses of camera j in camera i for all i != j."""
    num_views = c2w.shape[1]
    rel = invert_rigid(c2w)[:, :, None] @ c2w[:, None, :]  # [b, i, j] = inv(P_i) P_j
    off_diagonal = ~torch.eye(num_views, dtype=torch.bool, device=c2w.device)
    return rel[:, off_diagonal]


def geodesic_angle(rot_a: Tensor, rot_b: Tensor, eps: float = 1e-6) -> Tensor:
    """Rotation angle in radians between (..., 3, 3) rotations.

    The cosine is kept inside (-1, 1) by ``eps`` because the arccos gradient is infinite at +-1
    (identical rotations are common: every pair is its own reverse pair).
    """
    rel = rot_a.transpose(-1, -2) @ rot_b
    cos = (rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.arccos(cos.clamp(-1 + eps, 1 - eps))


def pose_loss(pred_c2w: Tensor, gt_c2w: Tensor, weights: LossWeights = LossWeights()) -> tuple[Tensor, Tensor, Tensor]:
    """Relative-pose loss over all ordered pairs of context views.

    Returns (rotation + alpha * translation, rotation term, translation term), unweighted by
    ``weights.pose``. Needs at least two views; with one it returns zeros.
    """
    if pred_c2w.shape[1] < 2:
        zero = pred_c2w.sum() * 0
        return zero, zero, zero
    pred_rel = relative_poses(pred_c2w.float())
    gt_rel = relative_poses(gt_c2w.float())
    rotation = geodesic_angle(pred_rel[..., :3, :3], gt_rel[..., :3, :3]).mean()
    translation = F.huber_loss(pred_rel[..., :3, 3], gt_rel[..., :3, 3], delta=weights.huber_delta)
    return rotation + weights.pose_translation * translation, rotation, translation


def psnr(rendered: Tensor, target: Tensor) -> Tensor:
    """PSNR in dB of images in [0, 1] (clipped first), averaged over everything."""
    mse = F.mse_loss(rendered.float().clamp(0, 1), target.float().clamp(0, 1))
    return -10 * torch.log10(mse.clamp_min(1e-10))
