"""Camera and rotation maths shared by the model, the renderer and the file formats.

Conventions used throughout the project:
  * cameras are camera-to-world (c2w) 4x4 matrices in OpenCV axes (x right, y down,
    z forward) unless a name says otherwise;
  * quaternions are (w, x, y, z) and need not be normalised on input;
  * intrinsics K are 3x3 in pixels; "normalised" K divides the first row by the
    width and the second by the height.
"""

from __future__ import annotations

import torch
from torch import Tensor

# OpenCV camera axes -> OpenGL/Blender camera axes (flip y and z).
OPENCV_TO_OPENGL = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0]))


def quat_to_matrix(quats: Tensor) -> Tensor:
    """(..., 4) wxyz quaternions -> (..., 3, 3) rotation matrices."""
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(rot: Tensor) -> Tensor:
    """(..., 3, 3) rotation matrices -> (..., 4) unit wxyz quaternions with w >= 0."""
    m = rot
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # Four candidate magnitudes; pick the best-conditioned branch per element.
    mags = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1
    ).clamp_min(0).sqrt()
    candidates = torch.stack(
        [
            torch.stack([mags[..., 0] ** 2, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            torch.stack([m[..., 2, 1] - m[..., 1, 2], mags[..., 1] ** 2, m[..., 1, 0] + m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0]], -1),
            torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] + m[..., 0, 1], mags[..., 2] ** 2, m[..., 2, 1] + m[..., 1, 2]], -1),
            torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 2, 0] + m[..., 0, 2], m[..., 2, 1] + m[..., 1, 2], mags[..., 3] ** 2], -1),
        ],
        dim=-2,
    ) / (2 * mags[..., None].clamp_min(0.1))
    best = mags.argmax(dim=-1)
    q = torch.gather(candidates, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def build_covariance(scales: Tensor, quats: Tensor) -> Tensor:
    """Sigma = R S S^T R^T from (..., 3) standard deviations and (..., 4) wxyz quaternions."""
    rs = quat_to_matrix(quats) * scales[..., None, :]
    return rs @ rs.transpose(-1, -2)


def covariance_to_scale_rotation(cov: Tensor) -> tuple[Tensor, Tensor]:
    """Inverse of `build_covariance`: (..., 3, 3) -> scales (..., 3), wxyz quaternions (..., 4).

    Uses an eigen-decomposition in float64; the eigenvector frame is made right-handed.
    """
    sym = 0.5 * (cov + cov.transpose(-1, -2))
    evals, evecs = torch.linalg.eigh(sym.double())
    det = torch.linalg.det(evecs)
    evecs = torch.cat([evecs[..., :2], evecs[..., 2:] * det[..., None, None].sign()], dim=-1)
    scales = evals.clamp_min(0).sqrt()
    return scales.to(cov.dtype), matrix_to_quat(evecs).to(cov.dtype)


def invert_rigid(mat: Tensor) -> Tensor:
    """Inverse of (..., 4, 4) rigid transforms."""
    rot_t = mat[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(mat)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -(rot_t @ mat[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1
    return out


def opencv_to_opengl(c2w: Tensor) -> Tensor:
    """Camera-to-world in OpenCV axes -> OpenGL/Blender/nerfstudio axes (and back: it is an involution)."""
    return c2w @ OPENCV_TO_OPENGL.to(c2w)


def normalize_intrinsics(K: Tensor, width: float, height: float) -> Tensor:
    out = K.clone()
    out[..., 0, :] = out[..., 0, :] / width
    out[..., 1, :] = out[..., 1, :] / height
    return out


def denormalize_intrinsics(K: Tensor, width: float, height: float) -> Tensor:
    out = K.clone()
    out[..., 0, :] = out[..., 0, :] * width
    out[..., 1, :] = out[..., 1, :] * height
    return out


def max_pairwise_distance(c2w: Tensor) -> Tensor:
    """Largest distance between any two camera centres of (..., V, 4, 4) poses."""
    centres = c2w[..., :3, 3]
    return torch.cdist(centres, centres).flatten(-2).max(dim=-1).values


def normalize_poses(c2w: Tensor, eps: float = 1e-6) -> tuple[Tensor, Tensor]:
    """Training/inference pose normalisation of (..., V, 4, 4) c2w poses.

    Translations are divided by the largest pairwise camera distance, then every pose is
    expressed relative to view 0. Returns (normalised poses, scale) with
    ``c2w = c2w[0] @ (normalised with translation * scale)``.
    Raises ValueError for coincident cameras (scale below ``eps``).
    """
    scale = max_pairwise_distance(c2w)
    if bool((scale < eps).any()):
        raise ValueError(
            "the given camera poses have coincident centres (largest pairwise distance "
            f"{float(scale.min()):.3g}); poses need a baseline, or run pose-free"
        )
    scaled = c2w.clone()
    scaled[..., :3, 3] = scaled[..., :3, 3] / scale[..., None, None]
    relative = invert_rigid(scaled[..., :1, :, :]) @ scaled
    return relative, scale


def rotation_angle_deg(rot_a: Tensor, rot_b: Tensor) -> Tensor:
    """Geodesic angle in degrees between (..., 3, 3) rotations."""
    rel = rot_a.transpose(-1, -2) @ rot_b
    cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return torch.rad2deg(torch.arccos(cos))


def check_rigid(c2w: Tensor, what: str = "camera pose", tol: float = 1e-3) -> None:
    """Raise ValueError unless (..., 4, 4) matrices are finite rigid transforms."""
    if c2w.shape[-2:] != (4, 4):
        raise ValueError(f"{what}: expected 4x4 matrices, got shape {tuple(c2w.shape)}")
    if not bool(torch.isfinite(c2w).all()):
        raise ValueError(f"{what}: contains NaN or infinite values")
    rot = c2w[..., :3, :3].double()
    eye = torch.eye(3, dtype=rot.dtype)
    ortho_err = (rot @ rot.transpose(-1, -2) - eye).abs().amax(dim=(-1, -2))
    det = torch.linalg.det(rot)
    bottom = (c2w[..., 3, :].double() - torch.tensor([0, 0, 0, 1.0], dtype=torch.float64)).abs().amax(-1)
    bad = (ortho_err > tol) | ((det - 1).abs() > tol) | (bottom > tol)
    if bool(bad.any()):
        idx = int(bad.flatten().nonzero()[0])
        raise ValueError(
            f"{what} {idx} is not a rigid transform (rotation orthogonality error "
            f"{float(ortho_err.flatten()[idx]):.3g}, det {float(det.flatten()[idx]):.4f}); "
            "pass camera-to-world matrices with a pure rotation and no scale or shear"
        )
