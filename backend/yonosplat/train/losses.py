"""The training losses of the YoNoSplat recipe, on plain tensors.

Weights (FACTS.md, "Training recipe"): MSE 1.0, LPIPS 0.05 (only when real VGG weights are
available), opacity 0.01, intrinsics 0.5, pose 0.1 with translation weighted 100 inside.
Every loss is computed in float32, whatever autocast did to its inputs.

One addition that is not in the paper: a point-map loss on the context views' local
Gaussian centres, for data that carries depth maps (our synthetic scenes). It is off by
default (weight 0); direct geometric supervision makes a small network learn geometry in
far fewer steps than the photometric loss alone, which is what a CPU budget needs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from ..core.geometry import invert_rigid, rotation_angle
from ..model.ice import pixel_rays


@dataclass(frozen=True)
class LossWeights:
    mse: float = 1.0
    lpips: float = 0.05
    opacity: float = 0.01
    intrinsics: float = 0.5
    pose: float = 0.1
    pose_translation: float = 100.0  # alpha inside the pose loss
    huber_delta: float = 0.1
    depth: float = 0.0  # the point-map loss (not in the paper; needs depth maps)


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
    rotation = rotation_angle(pred_rel[..., :3, :3], gt_rel[..., :3, :3], eps=1e-6).mean()
    translation = F.huber_loss(pred_rel[..., :3, 3], gt_rel[..., :3, 3], delta=weights.huber_delta)
    return rotation + weights.pose_translation * translation, rotation, translation


def pixel_plane_coords(intrinsics: Tensor, height: int, width: int) -> Tensor:
    """(..., 3, 3) normalised K -> (..., H*W, 2) camera-plane (x/z, y/z) of the pixel centres,
    row-major: the order of the network's per-pixel Gaussians (ICE's rays, divided by z)."""
    rays = pixel_rays(intrinsics.float(), height, width)  # (..., H, W, 3) unit directions
    plane = rays[..., :2] / rays[..., 2:]
    return plane.reshape(*plane.shape[:-3], height * width, 2)


def pointmap_loss(local_means: Tensor, depth: Tensor, intrinsics: Tensor) -> Tensor:
    """Point-map loss of the predicted camera-frame centres (B, V, H*W, 3) against
    ground-truth depth (B, V, H, W), over the pixels whose depth is known (> 0).

    In the centre head's own parametrisation, (x/z, y/z, log z): the L1 error of log depth
    plus that of the camera-plane position against the pixel's ray. Log depth weighs near
    and far surfaces alike and keeps its gradient when a prediction is far off (a
    relative error in linear depth has almost none while the prediction is too near)."""
    height, width = depth.shape[-2:]
    z = depth.float().reshape(*depth.shape[:-2], height * width)
    valid = z > 0
    if not bool(valid.any()):
        return local_means.sum() * 0
    means = local_means.float()
    pred_z = means[..., 2].clamp_min(1e-6)
    depth_error = (pred_z.log() - z.clamp_min(1e-6).log()).abs()
    ray_error = (means[..., :2] / pred_z[..., None] - pixel_plane_coords(intrinsics, height, width)).abs().sum(-1)
    return (depth_error + ray_error)[valid].mean()
