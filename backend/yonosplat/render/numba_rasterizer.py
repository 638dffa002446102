"""The compiled CPU rasterizer: the PyTorch rasterizer with its compositing stage in Numba.

Projection (projection.py) and SH colours stay in torch, so their gradients flow through
ordinary autograd as in torch_rasterizer.py. Compositing follows splatting.py's contract
and rule (the same Gaussians, boxes, depth order, pixels and skip and stop rules) in
compiled loops over 16x16 tiles, one thread per tile (numba_kernels.py). Float32 CPU
tensors only. numba is an optional dependency (``pip install yonosplat[cpu]``); nothing
here imports it until a render needs it.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from torch import Tensor

from .projection import ALPHA_MAX, ALPHA_MIN
from .splatting import TRANSMITTANCE_MIN
from .torch_rasterizer import rasterize_torch

TILE = 16  # numba_kernels.TILE, repeated so that this module loads without numba


@functools.cache
def numba_available() -> bool:
    try:
        import numba  # noqa: F401
    except Exception:  # an unsupported numpy raises ImportError; a broken install may raise anything
        return False
    return True


def rasterize_numba(means: Tensor, covars: Tensor, opacities: Tensor, colors: Tensor, viewmats: Tensor,
                    Ks: Tensor, width: int, height: int, sh_degree: int | None, backgrounds: Tensor | None,
                    near_plane: float, far_plane: float) -> tuple[Tensor, Tensor, Tensor]:
    """torch_rasterizer.rasterize_torch's steps and results, with `composite_numba`."""
    return rasterize_torch(means, covars, opacities, colors, viewmats, Ks, width, height, sh_degree, backgrounds,
                           near_plane, far_plane, compositor=composite_numba)


def composite_numba(means2d: Tensor, conics: Tensor, opacities: Tensor, features: Tensor, depths: Tensor,
                    visible: Tensor, cov2d: Tensor, width: int, height: int) -> tuple[Tensor, Tensor]:
    """splatting.composite, compiled: accumulated features (C,H,W,F) and alpha (C,H,W)."""
    num_cams, num_gauss = visible.shape
    packed = torch.cat([means2d, conics, opacities.expand(num_cams, num_gauss)[..., None], features],
                       dim=-1).reshape(num_cams * num_gauss, 6 + features.shape[-1])
    tiles = _Tiles(means2d, cov2d, opacities, depths, visible, width, height)
    if tiles.gauss.shape[0] == 0:
        total = packed.new_zeros(num_cams * height * width, features.shape[-1] + 1) + 0 * packed.sum()
    else:
        total = _NumbaComposite.apply(packed, tiles, torch.is_grad_enabled() and packed.requires_grad)
    image = total.reshape(num_cams, height, width, -1)
    return image[..., :-1], image[..., -1]


class _Tiles:
    """The Gaussians that reach alpha 1/255 in the image, nearest first, with their pixel boxes
    (as splatting's `_Footprints`), binned into 16x16 tiles; numpy arrays for the kernels."""

    def __init__(self, means2d, cov2d, opacities, depths, visible, width: int, height: int):
        from . import numba_kernels

        arrays = (t.detach().contiguous().numpy() for t in (means2d, cov2d, opacities, depths, visible))
        self.gauss, camera, self.q_max, self.x0, self.x1, self.y0, self.y1 = numba_kernels.footprints(
            *arrays, width, height)
        self.num_cams, self.width, self.height = visible.shape[0], width, height
        self.tiles_x, self.tiles_y = -(-width // TILE), -(-height // TILE)
        self.offsets, self.entries = numba_kernels.bin_tiles(camera, self.x0, self.x1, self.y0, self.y1,
                                                             self.num_cams, self.tiles_x, self.tiles_y)

    def arrays(self):
        return self.gauss, self.q_max, self.x0, self.x1, self.y0, self.y1, self.offsets, self.entries


class _NumbaComposite(torch.autograd.Function):
    """packed (C*N, 6+F) Gaussian rows -> (P, F+1) weighted feature sums (last column: alpha)."""

    @staticmethod
    def forward(ctx, packed: Tensor, tiles: _Tiles, keep_for_backward: bool) -> Tensor:
        from . import numba_kernels

        rows = packed.detach().contiguous().numpy()
        num_pixels, num_features = tiles.num_cams * tiles.height * tiles.width, rows.shape[1] - 6
        total = np.zeros((num_pixels, num_features + 1), np.float32)
        final_t = np.ones(num_pixels, np.float32)
        drawn = np.zeros(num_pixels, np.int32)
        tile_drawn = np.zeros(tiles.offsets.shape[0] - 1, np.int64)
        with _parallel_settings():
            numba_kernels.forward(rows, *tiles.arrays(), tiles.width, tiles.height, tiles.tiles_x, tiles.tiles_y,
                                  *_thresholds(), TRANSMITTANCE_MIN, total, final_t, drawn, tile_drawn)
        if keep_for_backward:
            # Backward writes a gradient row per tile list entry up to the last one drawn.
            pair_offsets = np.concatenate([[0], np.cumsum(tile_drawn)])
            ctx.tiles, ctx.rows, ctx.final_t, ctx.drawn, ctx.pair_offsets = tiles, rows, final_t, drawn, pair_offsets
        return torch.from_numpy(total)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_total: Tensor):
        from . import numba_kernels

        tiles, rows, pair_offsets = ctx.tiles, ctx.rows, ctx.pair_offsets
        pair_grads = np.zeros((pair_offsets[-1], rows.shape[1]), np.float32)
        grad_rows = np.zeros_like(rows)
        with _parallel_settings():
            numba_kernels.backward(rows, *tiles.arrays(), ctx.final_t, ctx.drawn,
                                   grad_total.to(torch.float32).contiguous().numpy(), tiles.width, tiles.height,
                                   tiles.tiles_x, tiles.tiles_y, *_thresholds(), pair_offsets, pair_grads)
            numba_kernels.sum_pairs(pair_grads, pair_offsets, tiles.gauss, tiles.offsets, tiles.entries,
                                    tiles.tiles_x * tiles.tiles_y, grad_rows)
        return torch.from_numpy(grad_rows), None, None


def _thresholds():
    """ALPHA_MIN and ALPHA_MAX as the float32 values the reference compares float32 alphas with."""
    return np.float32(ALPHA_MIN), np.float32(ALPHA_MAX)


def _parallel_settings():
    """As many threads as torch uses; tiles differ wildly in cost, so they are handed out
    one at a time rather than in one block per thread."""
    import numba

    numba.set_num_threads(max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))
    return numba.parallel_chunksize(1)
