"""One training example end to end: network -> Gaussians (mix-forcing) -> renders of the
target views -> the weighted sum of the recipe's losses.

A batch is a dict with "context" and "target", each holding
    image       (B, V, 3, H, W) float in [0, 1]
    extrinsics  (B, V, 4, 4) camera-to-world, OpenCV axes, normalised poses
    intrinsics  (B, V, 3, 3) normalised K (first row / W, second row / H)
and optionally "near"/"far" (B, V) in the same normalised units, and "depth" (B, V, H, W)
z-depth in those units (0 = unknown) for the point-map loss.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..core import Cameras, GaussianScene
from ..core.geometry import denormalize_intrinsics
from ..evaluation.metrics import psnr
from .losses import LossWeights, intrinsics_loss, mse_loss, opacity_loss, pointmap_loss, pose_loss
from .mix_forcing import targets_in_predicted_frame


@dataclass
class StepResult:
    loss: Tensor  # weighted total, differentiable
    parts: dict[str, float]  # weighted parts (loss_mse, ...) and diagnostics (psnr, ...)
    renders: Tensor | None = field(repr=False)  # (B, T, 3, H, W) detached; None when nothing was rendered


def render_views(scene: GaussianScene, c2w: Tensor, intrinsics: Tensor, height: int, width: int,
                 near: float) -> Tensor:
    """Render one scene at cameras c2w (T, 4, 4) with normalised intrinsics (T, 3, 3) -> (T, 3, H, W)."""
    from ..render import render

    cameras = Cameras.of_size(c2w.float(), denormalize_intrinsics(intrinsics.float(), width, height), width, height)
    return render(scene, cameras, near_plane=near, render_mode="RGB").colors.permute(0, 3, 1, 2)


def compute_step(model, batch: dict, use_gt_poses: bool, weights: LossWeights = LossWeights(),
                 lpips=None, autocast_dtype: torch.dtype | None = None,
                 give_intrinsics: bool = True, render: bool = True) -> StepResult:
    """Forward, render and score one batch. ``lpips`` is a callable (pred, gt) -> per-image
    distance on (N, 3, H, W) images in [0, 1], or None to leave LPIPS out.

    ``render=False`` skips the rasterizer and every loss on Gaussian appearance (MSE, LPIPS
    and opacity, which alone would drive opacities to zero): only the geometric losses (pose,
    intrinsics, point map) remain. Such a step costs the network alone, several times less
    than a rendered one on a CPU."""
    ctx = batch["context"]
    images = ctx["image"]
    out = model(images, intrinsics=ctx["intrinsics"] if give_intrinsics else None, autocast_dtype=autocast_dtype)

    gt_context = ctx["extrinsics"].float()
    parts: dict[str, Tensor] = {}
    rendered = None
    if render:
        rendered = _render_targets(out, batch, use_gt_poses)
        gt_images = batch["target"]["image"].float()
        parts["loss_mse"] = weights.mse * mse_loss(rendered, gt_images)
        if lpips is not None and weights.lpips > 0:
            parts["loss_lpips"] = weights.lpips * lpips(rendered.flatten(0, 1), gt_images.flatten(0, 1)).mean()
        parts["loss_opacity"] = weights.opacity * opacity_loss(out.opacities)
    parts["loss_intrinsics"] = weights.intrinsics * intrinsics_loss(out.focal, ctx["intrinsics"])
    pose_total, rot_err, trans_err = pose_loss(out.c2w, gt_context, weights)
    parts["loss_pose"] = weights.pose * pose_total
    if weights.depth > 0 and "depth" in ctx:
        parts["loss_depth"] = weights.depth * pointmap_loss(out.local_means, ctx["depth"], ctx["intrinsics"])
    total = sum(parts.values())
    if not render and weights.depth > 0 and "depth" not in ctx:
        # A batch without depth maps: the centre head still takes part (with a zero gradient),
        # as DDP requires of every trained parameter on every rank.
        total = total + out.local_means.sum() * 0

    logged = {k: float(v.detach()) for k, v in parts.items()}
    if weights.depth > 0 and "loss_depth" not in logged:
        logged["loss_depth"] = float("nan")  # every step logs the same keys (DDP averages them by key)
    logged["psnr"] = float(psnr(rendered.detach().flatten(0, 1), gt_images.flatten(0, 1)).mean()) if render \
        else float("nan")
    logged["pose_rot_rad"] = float(rot_err.detach())
    logged["pose_trans_huber"] = float(trans_err.detach())
    return StepResult(loss=total, parts=logged, renders=rendered.detach() if render else None)


def _render_targets(out, batch: dict, use_gt_poses: bool) -> Tensor:
    """Aggregate the context views' Gaussians (with ground-truth or predicted poses, see
    mix_forcing.py) and render them at the target cameras -> (B, T, 3, H, W)."""
    from ..model.gaussians import to_world

    ctx, tgt = batch["context"], batch["target"]
    b, _, _, height, width = tgt["image"].shape
    gt_context = ctx["extrinsics"].float()
    if use_gt_poses:
        gaussians = to_world(out, gt_context)
        target_c2w = tgt["extrinsics"].float()
        scale = torch.ones(b, device=gt_context.device)
    else:
        # Gaussians in the predicted frame; targets follow them there.
        gaussians = to_world(out, out.c2w.float())
        target_c2w, scale = targets_in_predicted_frame(gt_context, tgt["extrinsics"], out.c2w)
    renders = []
    for i in range(b):
        base_near = float(tgt["near"][i].min()) if "near" in tgt else 0.01
        renders.append(render_views(gaussians[i], target_c2w[i], tgt["intrinsics"][i], height, width,
                                    base_near * float(scale[i])))
    return torch.stack(renders)
