"""Photometric refinement through the differentiable renderer: `yonosplat reconstruct --refine`.

* `post_optimize`: the optional test-time optimisation of the paper: context camera
  corrections, Gaussian means and colours fitted to the context images.
* `refine_reconstruction`: `post_optimize` for users, on a `Reconstruction`.
* the pieces every photometric loop shares (`render_at`, `pose_delta`,
  `optimisation_inputs`, `photometric_loss`); the evaluation's target-pose alignment
  (`evaluation.align`) is built from them.

The loops report progress(stage, fraction) and stop with `Cancelled` when
``cancel.is_set()``.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from .core import Cameras, GaussianScene
from .core.geometry import build_covariance, max_pairwise_distance
from .errors import InputError, stop_if_cancelled
from .reconstruction import Reconstruction

Progress = Callable[[str, float], None]


DEFAULT_DEPTH_RANGE = (0.01, 1e10)


def scene_tensors(gaussians: GaussianScene, device=None) -> GaussianScene:
    """A detached float32 torch copy of a scene (numpy, torch, or the network's batch of one)."""
    if gaussians.means.ndim == 3:  # batched network output
        if gaussians.means.shape[0] != 1:
            raise InputError(f"refinement takes one scene at a time, got a batch of {gaussians.means.shape[0]}")
        gaussians = gaussians[0]
    if device is None:
        device = gaussians.means.device if isinstance(gaussians.means, Tensor) else "cpu"
    scene = gaussians.to_torch(device)
    return dataclasses.replace(scene, **{name: getattr(scene, name).detach() for name in GaussianScene.PER_GAUSSIAN})


def render_at(scene: GaussianScene, c2w: Tensor, K: Tensor, width: int, height: int,
              background: Tensor | None = None, depth_range: tuple[float, float] = DEFAULT_DEPTH_RANGE,
              covars: Tensor | None = None) -> Tensor:
    """(C, H, W, 3) images of ``scene`` from c2w (C, 4, 4) cameras with pixel K (C, 3, 3);
    Gaussians outside ``depth_range`` (near, far) in camera z are not drawn. ``covars``: the
    scene's 3D covariances, when the caller keeps them (its shapes stay fixed)."""
    from .render import render

    return render(scene, Cameras.of_size(c2w, K, width, height), background=background,
                  near_plane=float(depth_range[0]), far_plane=float(depth_range[1]), render_mode="RGB",
                  covars=covars).colors


def _skew(w: Tensor) -> Tensor:
    zero = torch.zeros_like(w[..., 0])
    return torch.stack([zero, -w[..., 2], w[..., 1], w[..., 2], zero, -w[..., 0], -w[..., 1], w[..., 0], zero],
                       dim=-1).reshape(*w.shape[:-1], 3, 3)


def pose_delta(axis_angle: Tensor, translation: Tensor) -> Tensor:
    """(..., 4, 4) rigid transforms from (..., 3) axis-angle rotations and (..., 3) translations."""
    out = torch.zeros(*axis_angle.shape[:-1], 4, 4, dtype=axis_angle.dtype, device=axis_angle.device)
    out[..., :3, :3] = torch.linalg.matrix_exp(_skew(axis_angle))  # exact and smooth at zero
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1
    return out


def _images_tensor(images, device, what: str, count: int, width: int | None = None, height: int | None = None) -> Tensor:
    tensor = torch.as_tensor(np.asarray(images) if not isinstance(images, Tensor) else images)
    if tensor.ndim != 4 or tensor.shape[-1] != 3 or tensor.shape[0] != count:
        raise InputError(f"{what}: expected {count} images shaped (H, W, 3), got an array of shape {tuple(tensor.shape)}")
    if width is not None and (tensor.shape[2], tensor.shape[1]) != (width, height):
        raise InputError(f"{what}: images are {tensor.shape[2]}x{tensor.shape[1]}, the cameras expect {width}x{height}")
    if tensor.dtype == torch.uint8:
        tensor = tensor.float() / 255.0
    return tensor.to(device, torch.float32)


def optimisation_inputs(gaussians, c2w, K, images, what: str):
    """The scene, its 3D covariances (both loops keep its shapes fixed, so they are built once,
    not every step), float32 poses and pixel K on the scene's device, and the images as
    (V, H, W, 3) float, checked against the number of poses -- the common start of every
    refinement."""
    splats = scene_tensors(gaussians)
    device = splats.means.device
    poses = torch.as_tensor(c2w, dtype=torch.float32).to(device)
    intrinsics = torch.as_tensor(K, dtype=torch.float32).to(device)
    covars = build_covariance(splats.scales, splats.rotations)
    return splats, covars, poses, intrinsics, _images_tensor(images, device, what, poses.shape[0])


def photometric_loss(rendered: Tensor, target: Tensor, lpips_model, lpips_weight: float) -> Tensor:
    loss = (rendered - target).pow(2).mean()
    if lpips_model is not None and lpips_weight > 0:
        loss = loss + lpips_weight * lpips_model(rendered.permute(0, 3, 1, 2), target.permute(0, 3, 1, 2)).mean()
    return loss


@dataclass
class PostOptResult:
    splats: GaussianScene  # torch; the Gaussians with optimised means and colours
    c2w: Tensor  # (V, 4, 4) optimised context poses
    losses: list[float]
    seconds: float


def post_optimize(gaussians, context_c2w, K, images, steps: int = 200, lr_pose: float = 0.005,
                  lr_means: float = 1.6e-3, lr_colors: float = 2.5e-3, scene_scale: float = 1.0,
                  fix_first_pose: bool = True, lpips_weight: float = 0.0, lpips_model=None,
                  background: Tensor | None = None, depth_range: tuple[float, float] = DEFAULT_DEPTH_RANGE,
                  progress: Progress | None = None, cancel=None) -> PostOptResult:
    """Jointly refine context camera corrections, Gaussian means and SH colours.

    The rates are the paper's, for scenes normalised to a unit camera baseline;
    ``scene_scale`` multiplies the translation and mean rates for other units. View 0
    stays fixed by default: it anchors the frame, which is otherwise free to drift.
    The loss is MSE (+ lpips_weight * LPIPS when a model is given).
    """
    start = time.perf_counter()
    splats, covars, c2w_init, intrinsics, target = optimisation_inputs(gaussians, context_c2w, K, images,
                                                                        "context images")
    device = splats.means.device
    num_views = c2w_init.shape[0]
    height, width = target.shape[1:3]

    means = splats.means.clone().requires_grad_(True)
    sh = splats.sh.clone().requires_grad_(True)
    rotation = torch.zeros(num_views, 3, device=device, requires_grad=True)
    translation = torch.zeros(num_views, 3, device=device, requires_grad=True)
    optimizer = torch.optim.Adam([
        {"params": [rotation], "lr": lr_pose},
        {"params": [translation], "lr": lr_pose * scene_scale},
        {"params": [means], "lr": lr_means * scene_scale},
        {"params": [sh], "lr": lr_colors},
    ])
    free = torch.ones(num_views, 1, device=device)
    if fix_first_pose:
        free[0] = 0
    losses = []
    for step in range(steps + 1):
        stop_if_cancelled(cancel, "refinement")
        c2w = c2w_init @ pose_delta(rotation * free, translation * free)
        rendered = render_at(dataclasses.replace(splats, means=means, sh=sh), c2w, intrinsics, width, height,
                             background, depth_range, covars)
        loss = photometric_loss(rendered, target, lpips_model, lpips_weight)
        losses.append(loss.detach().item())
        if step == steps:
            break
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if progress is not None:
            progress("post-optimising", (step + 1) / steps)
    with torch.no_grad():
        c2w = c2w_init @ pose_delta(rotation * free, translation * free)
    refined = dataclasses.replace(splats, means=means.detach(), sh=sh.detach())
    return PostOptResult(refined, c2w.detach(), losses, time.perf_counter() - start)


def _mse_to_psnr(mse: float) -> float:
    return float(-10 * np.log10(max(mse, 1e-10)))


def refine_reconstruction(reconstruction: Reconstruction, images=None, steps: int = 200,
                          progress: Progress | None = None, cancel=None,
                          device: str | torch.device | None = None) -> Reconstruction:
    """A copy of ``reconstruction`` with camera poses, Gaussian means and colours refined
    against its input views (`post_optimize` with the paper's rates).

    ``images``: (V, H, W, 3) views at the network's input size; by default the crops kept
    in ``reconstruction.images``. The copy's ``info["refine"]`` records the steps, the
    context PSNR before and after, and the time taken. ``device``: by default the one the
    reconstruction was made on (``info["device"]``), else the GPU when there is one.
    """
    if not isinstance(reconstruction, Reconstruction):
        raise InputError(f"refine_reconstruction needs a Reconstruction, got {type(reconstruction).__name__}")
    if steps < 1:
        raise InputError(f"refinement steps must be at least 1, got {steps}")
    views = reconstruction.images if images is None else images
    if views is None:
        raise InputError("this reconstruction kept no input images; pass images= (the views at the network's input size)")
    width, height = reconstruction.model_size
    _images_tensor(views, "cpu", "refinement images", reconstruction.num_views, width, height)

    if device is None:
        device = reconstruction.info.get("device") or ("cuda" if torch.cuda.is_available() else "cpu")
    if torch.device(device).type == "cuda" and not torch.cuda.is_available():
        device = "cpu"
    scene = reconstruction.scene
    c2w = torch.tensor(reconstruction.c2w, dtype=torch.float32)  # a copy: the view is read-only
    # The paper's rates assume a unit camera baseline; a single view has none, so its
    # scale is the typical distance of its Gaussians instead.
    if reconstruction.num_views > 1:
        scale = float(max_pairwise_distance(c2w))
    else:
        scale = float(np.median(np.linalg.norm(scene.means - reconstruction.c2w[0, :3, 3], axis=1)))
    scale = scale if np.isfinite(scale) and scale > 1e-6 else 1.0

    intrinsics = torch.as_tensor(reconstruction.model_intrinsics).to(device)
    result = post_optimize(scene_tensors(scene, device), c2w.to(device), intrinsics, views, steps=steps,
                           scene_scale=scale, progress=progress, cancel=cancel)
    info = dict(reconstruction.info)
    info["refine"] = {
        "steps": steps,
        "context_psnr_before": _mse_to_psnr(result.losses[0]),
        "context_psnr_after": _mse_to_psnr(result.losses[-1]),
        "seconds": result.seconds,
    }
    # Moving the centres keeps each Gaussian's shape; the cameras move with their corrections.
    refined = dataclasses.replace(scene, means=result.splats.means.cpu().numpy().astype(np.float32),
                                  sh=result.splats.sh.cpu().numpy().astype(np.float32))
    cameras = dataclasses.replace(reconstruction.cameras, c2w=result.c2w.cpu().numpy().astype(np.float32))
    return dataclasses.replace(reconstruction, scene=refined, cameras=cameras, info=info)
