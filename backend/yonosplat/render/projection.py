"""Project 3D Gaussians into cameras (EWA splatting, as in 3DGS and gsplat).

Conventions: viewmats are world-to-camera in OpenCV axes (x right, y down, z forward),
K in pixels, pixel (i, j) has its centre at (j + 0.5, i + 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

# Added to every projected 2D covariance (in px^2) so that sub-pixel Gaussians still
# cover a pixel; gsplat's eps2d, without the opacity compensation term.
DILATION_PX2 = 0.3
# Alphas below this are skipped; above ALPHA_MAX they are capped (3DGS rasterizer).
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99


@dataclass
class Projected:
    """Per camera and Gaussian (C, N, ...) screen-space quantities."""

    means2d: Tensor  # (C, N, 2) pixels
    conics: Tensor  # (C, N, 3) inverse 2D covariance (a, b, c): q = a dx^2 + 2 b dx dy + c dy^2
    depths: Tensor  # (C, N) camera-space z
    cov2d: Tensor  # (C, N, 3) dilated 2D covariance (xx, xy, yy)
    visible: Tensor  # (C, N) bool: in front of the camera, inside near/far, non-degenerate
    cam_centres: Tensor  # (C, 3) camera centres in world space


def project(means: Tensor, covars: Tensor, viewmats: Tensor, Ks: Tensor, width: int, height: int,
            near_plane: float, far_plane: float) -> Projected:
    rot = viewmats[:, :3, :3]
    trans = viewmats[:, :3, 3]
    p_cam = torch.einsum("cij,nj->cni", rot, means) + trans[:, None, :]
    x, y, z = p_cam.unbind(-1)
    cov_cam = _rotate_covariances(covars, rot)

    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    visible = (z > near_plane) & (z < far_plane)
    # Avoid dividing by ~0 for culled Gaussians; their values are masked out later.
    z_safe = torch.where(visible, z, torch.ones_like(z))

    # The Jacobian is evaluated at a point clamped to a little beyond the image edges
    # (as 3DGS does) so that Gaussians far outside the view do not blow up.
    lim_x_pos = (width - cx) / fx + 0.3 * (0.5 * width / fx)
    lim_x_neg = cx / fx + 0.3 * (0.5 * width / fx)
    lim_y_pos = (height - cy) / fy + 0.3 * (0.5 * height / fy)
    lim_y_neg = cy / fy + 0.3 * (0.5 * height / fy)
    tx = z_safe * torch.maximum(torch.minimum(x / z_safe, lim_x_pos), -lim_x_neg)
    ty = z_safe * torch.maximum(torch.minimum(y / z_safe, lim_y_pos), -lim_y_neg)
    # J Sigma J^T with the EWA Jacobian J = [[fx/z, 0, -fx tx/z^2], [0, fy/z, -fy ty/z^2]],
    # written out: its zeros make this a few elementwise products instead of batched 3x3 matmuls.
    j00, j02 = fx / z_safe, -fx * tx / z_safe**2
    j11, j12 = fy / z_safe, -fy * ty / z_safe**2
    # One unbind, not six indexing ops: each indexing op's backward fills a whole (C, N, 3, 3)
    # gradient, the unbind's stacks its parts once.
    s00, s01, s02, _, s11, s12, _, _, s22 = cov_cam.reshape(*cov_cam.shape[:-2], 9).unbind(-1)
    cxx = j00 * j00 * s00 + 2 * j00 * j02 * s02 + j02 * j02 * s22 + DILATION_PX2
    cxy = j00 * j11 * s01 + j00 * j12 * s02 + j02 * j11 * s12 + j02 * j12 * s22
    cyy = j11 * j11 * s11 + 2 * j11 * j12 * s12 + j12 * j12 * s22 + DILATION_PX2
    det = cxx * cyy - cxy * cxy
    visible = visible & (det > 0)
    det_safe = torch.where(visible, det, torch.ones_like(det))
    conics = torch.stack([cyy / det_safe, -cxy / det_safe, cxx / det_safe], dim=-1)
    means2d = torch.stack([fx * x / z_safe + cx, fy * y / z_safe + cy], dim=-1)
    return Projected(means2d, conics, z, torch.stack([cxx, cxy, cyy], -1), visible, camera_centres(viewmats))


def camera_centres(viewmats: Tensor) -> Tensor:
    """(C, 3) world-space centres of world-to-camera matrices (C, 4, 4): -R^T t."""
    rot, trans = viewmats[:, :3, :3], viewmats[:, :3, 3]
    return -(rot.transpose(-1, -2) @ trans[..., None])[..., 0]


def _rotate_covariances(covars: Tensor, rot: Tensor) -> Tensor:
    """R Sigma R^T for every camera rotation (C,3,3) and covariance (N,3,3) -> (C,N,3,3).

    Done as two (3N x 3) @ (3 x 3) matrix products per camera: one large GEMM is far
    faster on CPU than N batched 3x3 products."""
    num = covars.shape[0]
    out = []
    for r in rot:
        half = (covars.reshape(3 * num, 3) @ r.t()).reshape(num, 3, 3)  # Sigma R^T
        # R (Sigma R^T) = ((Sigma R^T)^T R^T)^T
        out.append((half.transpose(1, 2).reshape(3 * num, 3) @ r.t()).reshape(num, 3, 3).transpose(1, 2))
    return torch.stack(out)
