"""Mix-forcing: build the Gaussians with ground-truth or with predicted context poses, and
express the ground-truth target cameras in whichever frame the Gaussians live in.

Frames. The dataset's ground-truth poses are normalised: relative to context view 0, with the
largest distance between context cameras equal to 1. The network's predicted poses are also
relative to its view 0, but their scale is free (the pose loss only pulls it towards 1).
When the Gaussians are placed with predicted poses, a target camera is rendered at its
ground-truth pose relative to context view 0, with the translation multiplied by

    s = max pairwise distance of predicted context centres / that of the ground truth,

then mapped by the predicted pose of view 0. The scale ``s`` is detached: it only says where
the target camera sits, and letting gradients through it would reward shrinking the scene.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..core.geometry import invert_rigid, max_pairwise_distance


def targets_in_predicted_frame(gt_context: Tensor, gt_targets: Tensor, pred_context: Tensor) -> tuple[Tensor, Tensor]:
    """Ground-truth target poses (B, T, 4, 4) re-expressed in the predicted context frame.

    gt_context (B, V, 4, 4) and pred_context (B, V, 4, 4) are c2w poses of the same views.
    Returns (target c2w (B, T, 4, 4), scale s (B,)). With a single context view the
    scale of the prediction is unknown and s = 1.
    """
    gt_context, gt_targets, pred_context = gt_context.float(), gt_targets.float(), pred_context.detach().float()
    if gt_context.shape[1] >= 2:
        scale = max_pairwise_distance(pred_context) / max_pairwise_distance(gt_context).clamp_min(1e-8)
    else:
        scale = torch.ones(gt_context.shape[0], device=gt_context.device)
    relative = invert_rigid(gt_context[:, :1]) @ gt_targets  # targets in GT camera-0 coordinates
    relative = relative.clone()
    relative[..., :3, 3] = relative[..., :3, 3] * scale[:, None, None]
    return pred_context[:, :1] @ relative, scale


def use_ground_truth_poses(probability: float, generator: torch.Generator) -> bool:
    """Draw the mix-forcing decision from the training generator (so a resumed run repeats it)."""
    return bool(torch.rand((), generator=generator) < probability)
