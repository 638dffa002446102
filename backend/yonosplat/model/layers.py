"""Transformer building blocks shared by the encoder, the decoder and the heads.

Attribute names follow the released checkpoint (qkv, proj, ls1.gamma, mlp.fc1 ...) so its
tensors load without renaming. Attention always goes through
`scaled_dot_product_attention`: memory stays linear in the token count.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def layer_norm(dim: int) -> nn.LayerNorm:
    return nn.LayerNorm(dim, eps=1e-6)


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int, out: int | None = None):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, out or dim)

    def forward(self, x: Tensor) -> Tensor:
        if _fusable_bf16_inference(x, self.fc1) and isinstance(self.act, nn.GELU) and self.act.approximate == "none":
            # oneDNN applies bias and GELU in the GEMM's epilogue: two passes over the
            # widest activation (4x the width) saved.
            hidden = torch.ops.mkldnn._linear_pointwise(x.to(torch.bfloat16), self.fc1.weight, self.fc1.bias,
                                                        "gelu", [], "none")
            return self.fc2(hidden)
        return self.fc2(self.act(self.fc1(x)))


def _fusable_bf16_inference(x: Tensor, linear: nn.Linear) -> bool:
    """True for a CPU forward pass without autograd through a Linear stored in bfloat16 (the
    bf16 inference mode), where oneDNN's fused linear-pointwise kernels are available."""
    return (FUSED_CPU_KERNELS and linear.weight.dtype == torch.bfloat16 and x.device.type == "cpu"
            and not torch.is_grad_enabled() and _onednn_bf16())


@functools.cache  # asked on every MLP forward; the answer is fixed for the process
def _onednn_bf16() -> bool:
    """oneDNN with native bf16 on this CPU (AVX-512 BF16 or AMX); elsewhere plain autocast is faster."""
    return torch.backends.mkldnn.is_available() and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


# Switch for the fused kernels above and the one-pass residuals below (tests and benchmarks
# compare both paths).
FUSED_CPU_KERNELS = True


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma

    def add_to(self, residual: Tensor, x: Tensor) -> Tensor:
        """residual + x * gamma in one pass (every device and mode; the same type promotion
        as the two-step form, so a bf16 x still updates a float32 residual)."""
        return torch.addcmul(residual, x, self.gamma)


class PatchEmbed(nn.Module):
    """Non-overlapping patches -> tokens (B, h*w, dim), optionally layer-normed."""

    def __init__(self, patch: int, in_channels: int, dim: int, norm: bool = False):
        super().__init__()
        self.proj = nn.Conv2d(in_channels, dim, kernel_size=patch, stride=patch)
        self.norm = layer_norm(dim) if norm else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        return self.norm(self.proj(x).flatten(2).transpose(1, 2))


class RotaryPositions:
    """Integer (row, col) token positions (B, N, 2), with a cache for the RoPE tables built
    from them: every block that attends over the same tokens shares one set of tables."""

    def __init__(self, positions: Tensor):
        self.positions = positions
        self._tables: dict = {}

    def cached(self, key, build):
        if key not in self._tables:
            self._tables[key] = build()
        return self._tables[key]

    def reshape(self, batch: int, tokens: int) -> "RotaryPositions":
        """The same positions grouped differently, e.g. all views of a scene for global attention."""
        return RotaryPositions(self.positions.reshape(batch, tokens, 2))


class RoPE2D(nn.Module):
    """2D rotary position embedding: half of each head's channels rotate with the token's
    row, the other half with its column (each half as two quarters, CroCo-style)."""

    def __init__(self, frequency: float = 100.0):
        super().__init__()
        self.frequency = frequency

    def _tables(self, positions: Tensor, head_dim: int, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """cos and signed sin (B, 1, N, head_dim) such that rope(x) = x cos + swap(x) sin."""
        quarter = head_dim // 4
        inv_freq = 1.0 / (self.frequency ** (torch.arange(0, 2 * quarter, 2, device=positions.device,
                                                           dtype=torch.float32) / (2 * quarter)))
        rows, cols = (positions[..., axis].to(torch.float32)[..., None] * inv_freq for axis in (0, 1))
        cos = torch.cat([rows.cos(), rows.cos(), cols.cos(), cols.cos()], dim=-1)[:, None]
        sin = torch.cat([-rows.sin(), rows.sin(), -cols.sin(), cols.sin()], dim=-1)[:, None]
        return cos.to(dtype), sin.to(dtype)

    def forward(self, x: Tensor, positions: Tensor | RotaryPositions) -> Tensor:
        """x: (B, heads, N, head_dim); positions: (B, N, 2) as (row, col), or RotaryPositions."""
        if not isinstance(positions, RotaryPositions):
            positions = RotaryPositions(positions)
        head_dim = x.shape[-1]
        cos, sin = positions.cached((self.frequency, head_dim, x.dtype, x.device),
                                    lambda: self._tables(positions.positions, head_dim, x.dtype))
        q0, q1, q2, q3 = x.chunk(4, dim=-1)
        return x * cos + torch.cat([q1, q0, q3, q2], dim=-1) * sin


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int, qk_norm: bool = False, rope: RoPE2D | None = None):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)
        head_dim = dim // heads
        if qk_norm:
            self.q_norm = nn.LayerNorm(head_dim)
            self.k_norm = nn.LayerNorm(head_dim)
        else:
            self.q_norm = self.k_norm = nn.Identity()
        self.rope = rope

    def forward(self, x: Tensor, positions: Tensor | None = None) -> Tensor:
        batch, tokens, dim = x.shape
        qkv = self.qkv(x).reshape(batch, tokens, 3, self.heads, dim // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q, k = self.q_norm(q).to(v.dtype), self.k_norm(k).to(v.dtype)
        if self.rope is not None:
            q, k = self.rope(q, positions), self.rope(k, positions)
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(batch, tokens, dim))


class Block(nn.Module):
    """Pre-norm transformer block; LayerScale when `layer_scale` is given."""

    def __init__(
        self,
        dim: int,
        heads: int,
        mlp_ratio: float = 4.0,
        layer_scale: float | None = None,
        qk_norm: bool = False,
        rope: RoPE2D | None = None,
    ):
        super().__init__()
        self.norm1 = layer_norm(dim)
        self.attn = Attention(dim, heads, qk_norm=qk_norm, rope=rope)
        self.ls1 = LayerScale(dim, layer_scale) if layer_scale else nn.Identity()
        self.norm2 = layer_norm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, layer_scale) if layer_scale else nn.Identity()

    def forward(self, x: Tensor, positions: Tensor | None = None) -> Tensor:
        x = _residual(x, self.ls1, self.attn(self.norm1(x), positions))
        return _residual(x, self.ls2, self.mlp(self.norm2(x)))


def _residual(x: Tensor, scale: nn.Module, update: Tensor) -> Tensor:
    if FUSED_CPU_KERNELS and isinstance(scale, LayerScale):
        return scale.add_to(x, update)
    return x + scale(update)


def grid_positions(batch: int, rows: int, cols: int, device: torch.device, offset: int = 0) -> Tensor:
    """(batch, rows*cols, 2) integer (row, col) positions in row-major order."""
    r = torch.arange(rows, device=device)
    c = torch.arange(cols, device=device)
    grid = torch.stack(torch.meshgrid(r, c, indexing="ij"), dim=-1).reshape(1, rows * cols, 2)
    return (grid + offset).expand(batch, -1, -1)


def with_special_positions(positions: Tensor, num_special: int) -> Tensor:
    """Prepend (0, 0) positions for register tokens (patch positions start at 1)."""
    zeros = positions.new_zeros(positions.shape[0], num_special, 2)
    return torch.cat([zeros, positions], dim=1)
