"""The pure-PyTorch rasterizer: runs anywhere torch runs, differentiable end to end.

Steps: project every Gaussian into every camera (projection.py), evaluate colours
(RGB, or SH from the direction camera centre -> mean), then composite front to back
(splatting.py). Gradients flow to means, covariances (or scales and quaternions),
opacities, colours/SH and the world-to-camera matrices through ordinary autograd.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .projection import project
from ..core.sh import evaluate_sh
from .splatting import composite


def rasterize_torch(means: Tensor, covars: Tensor, opacities: Tensor, colors: Tensor, viewmats: Tensor,
                    Ks: Tensor, width: int, height: int, sh_degree: int | None, backgrounds: Tensor | None,
                    near_plane: float, far_plane: float, render_mode: str = "RGB+ED", compositor=composite,
                    projector=project) -> tuple[Tensor, Tensor, Tensor | None]:
    """Project, colour, composite (camera depth as one more feature, unless render_mode is
    "RGB"). ``projector`` and ``compositor`` are `projection.project` and
    `splatting.composite`, or drop-ins of the same contracts (the numba backend's)."""
    proj = projector(means, covars, viewmats, Ks, width, height, near_plane, far_plane)
    if sh_degree is None:
        rgb = colors if colors.dim() == 3 else colors[None].expand(viewmats.shape[0], -1, -1)
    elif sh_degree == 0:  # one colour per Gaussian, shared by the cameras: no view directions
        rgb = evaluate_sh(colors, means, 0)[None].expand(viewmats.shape[0], -1, -1)  # means: only their shape
    else:
        view_dirs = means[None] - proj.cam_centres[:, None, :]
        rgb = evaluate_sh(colors[None], view_dirs, sh_degree)
    with_depth = render_mode == "RGB+ED"
    features = torch.cat([rgb, proj.depths[..., None]], dim=-1) if with_depth else rgb
    accumulated, alphas = compositor(proj.means2d, proj.conics, opacities, features, proj.depths,
                                     proj.visible, proj.cov2d, width, height)
    num_channels = rgb.shape[-1]
    render = accumulated[..., :num_channels]
    if backgrounds is not None:
        render = render + (1 - alphas[..., None]) * backgrounds[:, None, None, :]
    if not with_depth:
        return render, alphas[..., None], None
    # Expected depth: weighted depth normalised by alpha (gsplat's "ED").
    depths = accumulated[..., num_channels:] / alphas[..., None].clamp_min(1e-10)
    return render, alphas[..., None], depths
