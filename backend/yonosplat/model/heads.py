"""Prediction heads: a small frame-wise transformer per output, then a per-pixel linear
projection (centres and Gaussian parameters) or a pooled MLP (camera pose)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .layers import Block, RoPE2D


class TokenDecoder(nn.Module):
    """Linear in -> `depth` RoPE blocks (frame-wise) -> linear out."""

    def __init__(self, in_dim: int, dim: int, out_dim: int, depth: int, heads: int, mlp_ratio: float, rope: RoPE2D):
        super().__init__()
        self.projects = nn.Linear(in_dim, dim)
        self.blocks = nn.ModuleList(Block(dim, heads, mlp_ratio, rope=rope) for _ in range(depth))
        self.linear_out = nn.Linear(dim, out_dim)
        self.gradient_checkpointing = False

    def forward(self, x: Tensor, positions: Tensor) -> Tensor:
        x = self.projects(x)
        for block in self.blocks:
            if self.gradient_checkpointing and self.training:
                x = torch.utils.checkpoint.checkpoint(block, x, positions, use_reentrant=False)
            else:
                x = block(x, positions)
        return self.linear_out(x)


class PixelHead(nn.Module):
    """Each token predicts a patch x patch block of pixels with `channels` values each."""

    def __init__(self, dim: int, channels: int, patch: int):
        super().__init__()
        self.patch = patch
        self.proj = nn.Linear(dim, channels * patch * patch)

    def forward(self, tokens: Tensor, rows: int, cols: int) -> Tensor:
        """(B, rows*cols, dim) -> (B, rows*patch, cols*patch, channels)."""
        feat = self.proj(tokens).reshape(tokens.shape[0], rows, cols, -1).permute(0, 3, 1, 2)
        return F.pixel_shuffle(feat, self.patch).permute(0, 2, 3, 1)


class ResidualMlp(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.res_conv1 = nn.Linear(dim, dim)
        self.res_conv2 = nn.Linear(dim, dim)
        self.res_conv3 = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.res_conv3(F.relu(self.res_conv2(F.relu(self.res_conv1(x))))))
        return x + y


def rotation_from_9d(m: Tensor) -> Tensor:
    """Closest rotation (by SVD) to a (..., 9) matrix whose rows are first made unit length."""
    m = F.normalize(m.reshape(*m.shape[:-1], 3, 3), dim=-1).transpose(-1, -2)
    u, _, vh = torch.linalg.svd(m)
    v = vh.transpose(-1, -2)
    det = torch.linalg.det(v @ u.transpose(-1, -2))
    v = torch.cat([v[..., :2], v[..., 2:] * det[..., None, None]], dim=-1)
    return v @ u.transpose(-1, -2)


class CameraHead(nn.Module):
    """Per-view tokens -> camera-to-world pose (translation + SVD-orthogonalised rotation)."""

    def __init__(self, dim: int):
        super().__init__()
        self.res_conv = nn.ModuleList(ResidualMlp(dim) for _ in range(2))
        self.more_mlps = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim), nn.ReLU())
        self.fc_t = nn.Linear(dim, 3)
        self.fc_rot = nn.Linear(dim, 9)

    def forward(self, tokens: Tensor) -> Tensor:
        """(B, tokens, dim) patch tokens -> (B, 4, 4) c2w."""
        for block in self.res_conv:
            tokens = block(tokens)
        feat = self.more_mlps(tokens.mean(dim=1)).float()
        with torch.autocast(device_type=feat.device.type, enabled=False):
            translation = self.fc_t(feat)
            rotation = rotation_from_9d(self.fc_rot(feat))
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], device=feat.device).expand(feat.shape[0], 1, 4)
        return torch.cat([torch.cat([rotation, translation[..., None]], dim=-1), bottom], dim=1)
