"""DINOv2 ViT encoder with register tokens (the image encoder of YoNoSplat)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import ModelConfig
from .layers import Block, PatchEmbed, layer_norm


class DinoEncoder(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        dim = cfg.embed_dim
        self.patch_size = cfg.patch_size
        self.num_registers = cfg.encoder_registers
        grid = cfg.pos_embed_size // cfg.patch_size
        self.patch_embed = PatchEmbed(cfg.patch_size, 3, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, cfg.encoder_registers, dim))
        self.blocks = nn.ModuleList(
            Block(dim, cfg.encoder_heads, cfg.mlp_ratio, layer_scale=1.0) for _ in range(cfg.encoder_depth)
        )
        self.norm = layer_norm(dim)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        nn.init.normal_(self.register_tokens, std=1e-6)

    def position_embedding(self, rows: int, cols: int) -> Tensor:
        """Pretrained position embedding resized (bicubic, antialiased) to a rows x cols grid."""
        table = self.pos_embed
        side = math.isqrt(table.shape[1] - 1)
        if rows == cols == side:
            return table
        patches = table[:, 1:].float().reshape(1, side, side, -1).permute(0, 3, 1, 2)
        patches = F.interpolate(patches, size=(rows, cols), mode="bicubic", antialias=True)
        patches = patches.permute(0, 2, 3, 1).reshape(1, rows * cols, -1)
        return torch.cat([table[:, :1].float(), patches], dim=1).to(table.dtype)

    def forward(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """ImageNet-normalised (B, 3, H, W) -> (normed CLS token (B, dim), normed patch tokens (B, h*w, dim))."""
        rows, cols = images.shape[-2] // self.patch_size, images.shape[-1] // self.patch_size
        x = self.patch_embed(images)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1)
        x = x + self.position_embedding(rows, cols)
        registers = self.register_tokens.expand(x.shape[0], -1, -1)
        x = torch.cat([x[:, :1], registers, x[:, 1:]], dim=1)
        for block in self.blocks:
            x = block(x)
        x = self.norm(x)
        return x[:, 0], x[:, 1 + self.num_registers :]
