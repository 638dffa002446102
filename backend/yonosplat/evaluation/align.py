"""Pose-free evaluation's target cameras: each fitted to its image with the Gaussians held fixed.

`align_target_poses` gives each target camera an SE(3) correction (axis-angle +
translation, applied in the camera's own frame: c2w = c2w_init @ delta) fitted by Adam to
the target image, with the pieces of yonosplat.refine.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
from torch import Tensor

from ..errors import stop_if_cancelled
from ..refine import DEFAULT_DEPTH_RANGE, Progress, optimisation_inputs, photometric_loss, pose_delta, render_at


@dataclass
class AlignResult:
    c2w: Tensor  # (T, 4, 4) refined target poses
    losses: list[float]  # loss before each step, then the final loss
    seconds: float


def align_target_poses(gaussians, target_c2w_init, K, images, steps: int = 100, lr: float = 0.005,
                       lpips_weight: float = 0.0, lpips_model=None, final_lr_fraction: float = 1.0,
                       background: Tensor | None = None, depth_range: tuple[float, float] = DEFAULT_DEPTH_RANGE,
                       progress: Progress | None = None, cancel=None) -> AlignResult:
    """Fit each target camera's pose to its image with the Gaussians held fixed.

    target_c2w_init (T, 4, 4) OpenCV c2w in the Gaussians' frame; K (T, 3, 3) pixels of
    ``images`` (T, H, W, 3), uint8 or float in [0, 1]. Adam on per-target axis-angle and
    translation corrections, MSE (+ lpips_weight * LPIPS when a model is given).
    The paper's protocol keeps the rate constant (``final_lr_fraction=1``); a smaller
    fraction decays it exponentially, which settles closer to the optimum in few steps.
    """
    start = time.perf_counter()
    splats, covars, c2w_init, intrinsics, target = optimisation_inputs(gaussians, target_c2w_init, K, images,
                                                                        "target images")
    device = splats.means.device
    num_targets = c2w_init.shape[0]
    height, width = target.shape[1:3]

    rotation = torch.zeros(num_targets, 3, device=device, requires_grad=True)
    translation = torch.zeros(num_targets, 3, device=device, requires_grad=True)
    optimizer = torch.optim.Adam([rotation, translation], lr=lr)
    decay = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=final_lr_fraction ** (1 / max(steps, 1)))
    losses = []
    for step in range(steps + 1):
        stop_if_cancelled(cancel, "refinement")
        c2w = c2w_init @ pose_delta(rotation, translation)
        rendered = render_at(splats, c2w, intrinsics, width, height, background, depth_range, covars)
        loss = photometric_loss(rendered, target, lpips_model, lpips_weight)
        losses.append(loss.detach().item())
        if step == steps:  # the last pass only measures the final loss
            break
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        decay.step()
        if progress is not None:
            progress("aligning target poses", (step + 1) / steps)
    with torch.no_grad():
        refined = c2w_init @ pose_delta(rotation, translation)
    return AlignResult(refined.detach(), losses, time.perf_counter() - start)
