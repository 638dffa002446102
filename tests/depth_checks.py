"""Geometric checks on depth maps shared by the tests of the data engines (not a test file)."""

from __future__ import annotations

import torch

from yonosplat.train.losses import pixel_plane_coords


def back_project(depth: torch.Tensor, K_norm: torch.Tensor, c2w: torch.Tensor) -> torch.Tensor:
    """World points (H*W, 3) of a z-depth map (H, W) seen by a camera (normalised K, c2w)."""
    h, w = depth.shape
    rays = pixel_plane_coords(K_norm, h, w)
    z = depth.reshape(-1, 1)
    local = torch.cat([rays * z, z], dim=-1)
    return local @ c2w[:3, :3].T + c2w[:3, 3]


def depth_seen_from(points: torch.Tensor, K_norm: torch.Tensor, c2w: torch.Tensor, depth: torch.Tensor):
    """(projected z, depth map at the nearest pixel) for the points that land inside the view
    where the map knows the depth."""
    h, w = depth.shape
    w2c = torch.linalg.inv(c2w)
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    u = (K_norm[0, 0] * cam[:, 0] / cam[:, 2] + K_norm[0, 2]) * w
    v = (K_norm[1, 1] * cam[:, 1] / cam[:, 2] + K_norm[1, 2]) * h
    inside = (cam[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    sampled = depth[v[inside].long(), u[inside].long()]
    known = sampled > 0
    return cam[inside, 2][known], sampled[known]


def cross_view_depth_disagreement(sample: dict, min_points: int = 100) -> float:
    """Median relative disagreement between where the second context view's depth puts the
    scene and the depth the first view records there: small only when depth maps, poses and
    intrinsics follow one convention."""
    depth, K, c2w = sample["context_depth"], sample["context_K"], sample["context_c2w"]
    points = back_project(depth[1], K[1], c2w[1])[depth[1].reshape(-1) > 0]
    projected, recorded = depth_seen_from(points, K[0], c2w[0], depth[0])
    assert projected.numel() >= min_points, f"only {projected.numel()} points of view 1 land in view 0"
    return float(((projected - recorded).abs() / recorded).median())
