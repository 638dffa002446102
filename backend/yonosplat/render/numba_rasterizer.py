"""The compiled CPU rasterizer: the PyTorch rasterizer's steps with projection and
compositing in Numba.

Projection follows projection.py operation for operation, with a hand-written backward
(numba_projection.py); SH colours stay in torch. Compositing follows splatting.py's
contract and rule (the same Gaussians, boxes, depth order, pixels and stop rule) in
compiled loops over 16x16 tiles, one thread per tile (numba_kernels.py).
Float32 CPU tensors only. numba is an optional dependency (``pip install yonosplat[cpu]``);
nothing here imports it until a render needs it.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from torch import Tensor

from .projection import ALPHA_MAX, Projected, camera_centres, project
from .splatting import TRANSMITTANCE_MIN, composite, coverage_limit
from .torch_rasterizer import rasterize_torch



@functools.cache
def numba_available() -> bool:
    try:
        import numba  # noqa: F401
    except Exception:  # an unsupported numpy raises ImportError; a broken install may raise anything
        return False
    return True


def rasterize_numba(means: Tensor, covars: Tensor, opacities: Tensor, colors: Tensor, viewmats: Tensor,
                    Ks: Tensor, width: int, height: int, sh_degree: int | None, backgrounds: Tensor | None,
                    near_plane: float, far_plane: float,
                    render_mode: str = "RGB+ED") -> tuple[Tensor, Tensor, Tensor | None]:
    """torch_rasterizer.rasterize_torch's steps and results, with `project_numba` and
    `composite_numba`."""
    return rasterize_torch(means, covars, opacities, colors, viewmats, Ks, width, height, sh_degree, backgrounds,
                           near_plane, far_plane, render_mode, compositor=composite_numba, projector=project_numba)


def project_numba(means: Tensor, covars: Tensor, viewmats: Tensor, Ks: Tensor, width: int, height: int,
                  near_plane: float, far_plane: float) -> Projected:
    """projection.project, compiled. Intrinsics that need a gradient go through the PyTorch
    projection: the compiled backward has none for them."""
    if Ks.requires_grad:
        return project(means, covars, viewmats, Ks, width, height, near_plane, far_plane)
    means2d, conics, depths, cov2d, visible = _NumbaProject.apply(means, covars, viewmats, Ks, int(width),
                                                                   int(height), float(near_plane), float(far_plane))
    return Projected(means2d, conics, depths, cov2d, visible, camera_centres(viewmats))


class _NumbaProject(torch.autograd.Function):
    """(means, covars, viewmats, Ks) -> means2d, conics, depths (differentiable), cov2d, visible."""

    @staticmethod
    def forward(ctx, means, covars, viewmats, Ks, width, height, near_plane, far_plane):
        from . import numba_projection

        num_cams, num_gauss = viewmats.shape[0], means.shape[0]
        inputs = _projection_arrays(means, covars, viewmats, Ks)
        means2d = np.empty((num_cams, num_gauss, 2), np.float32)
        conics = np.empty((num_cams, num_gauss, 3), np.float32)
        depths = np.empty((num_cams, num_gauss), np.float32)
        cov2d = np.empty((num_cams, num_gauss, 3), np.float32)
        visible = np.empty((num_cams, num_gauss), np.bool_)
        _set_threads()
        numba_projection.project_forward(*inputs, width, height, near_plane, far_plane, means2d, conics, depths,
                                         cov2d, visible)
        # Saved as tensors (the arrays may share their memory): autograd then refuses a
        # backward after they were changed in place, instead of using the new values.
        ctx.save_for_backward(means, covars, viewmats, Ks)
        ctx.size, ctx.visible = (width, height), visible
        outputs = [torch.from_numpy(a) for a in (means2d, conics, depths, cov2d, visible)]
        ctx.mark_non_differentiable(outputs[3], outputs[4])
        return tuple(outputs)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_means2d, grad_conics, grad_depths, _grad_cov2d, _grad_visible):
        from . import numba_projection

        means, covars, viewmats, Ks = _projection_arrays(*ctx.saved_tensors)
        num_cams, num_gauss = viewmats.shape[0], means.shape[0]

        def as_array(grad, shape):  # autograd passes None for an output nothing used
            if grad is None:
                return np.zeros(shape, np.float32)
            return grad.to(torch.float32).numpy()  # any strides: the compositor's are views

        grad_means = np.zeros((num_gauss, 3), np.float64)  # sums over the cameras
        grad_covars = np.zeros((num_gauss if ctx.needs_input_grad[1] else 0, 9), np.float64)
        blocks = -(-num_gauss // numba_projection.BLOCK)  # each block sums its share of the camera gradients
        grad_view_blocks = np.zeros((blocks, num_cams, 12), np.float64)
        _set_threads()
        numba_projection.project_backward(means, covars, viewmats, Ks, *ctx.size, ctx.visible,
                                          as_array(grad_means2d, (num_cams, num_gauss, 2)),
                                          as_array(grad_conics, (num_cams, num_gauss, 3)),
                                          as_array(grad_depths, (num_cams, num_gauss)),
                                          grad_means, grad_covars, grad_view_blocks)
        grad_view = grad_view_blocks.sum(axis=0)
        grad_viewmats = torch.zeros(num_cams, 4, 4, dtype=torch.float32)
        grad_viewmats[:, :3, :3] = torch.from_numpy(grad_view[:, :9].reshape(num_cams, 3, 3))
        grad_viewmats[:, :3, 3] = torch.from_numpy(grad_view[:, 9:])
        grads = (torch.from_numpy(grad_means.astype(np.float32)),
                 torch.from_numpy(grad_covars.astype(np.float32).reshape(-1, 3, 3)), grad_viewmats)
        return tuple(g if wanted else None for g, wanted in zip(grads, ctx.needs_input_grad[:3])) + (None,) * 5


def _projection_arrays(means, covars, viewmats, Ks):
    """The projection kernels' inputs: means (N, 3), covariances (N, 9), viewmats, Ks."""
    num_gauss = means.shape[0]
    return [t.detach().reshape(num_gauss, size).contiguous().numpy() for t, size in ((means, 3), (covars, 9))] + \
        [t.detach().contiguous().numpy() for t in (viewmats, Ks)]


def composite_numba(means2d: Tensor, conics: Tensor, opacities: Tensor, features: Tensor, depths: Tensor,
                    visible: Tensor, cov2d: Tensor, width: int, height: int) -> tuple[Tensor, Tensor]:
    """splatting.composite, compiled: accumulated features (C,H,W,F) and alpha (C,H,W).
    A tile whose list reaches MAX_TILE_LIST entries (tens of millions of Gaussians over one
    16x16 tile) is beyond the kernels' float32 entry counts: such a render goes to
    splatting.composite."""
    from . import numba_kernels  # numba is imported when a render needs it

    num_cams, num_gauss = visible.shape
    tiles = _Tiles(means2d, cov2d, opacities, depths, visible, width, height)
    if tiles.longest_list() >= numba_kernels.MAX_TILE_LIST:
        return composite(means2d, conics, opacities, features, depths, visible, cov2d, width, height)
    inputs = (means2d, conics, opacities, features.expand(num_cams, num_gauss, -1))
    if tiles.gauss.shape[0] == 0:
        total = means2d.new_zeros(num_cams * height * width, features.shape[-1] + 1) + \
            0 * sum(t.sum() for t in inputs)  # keeps the graph: zero gradients
    else:
        total = _NumbaComposite.apply(tiles, torch.is_grad_enabled() and any(t.requires_grad for t in inputs),
                                      *inputs)
    image = total.reshape(num_cams, height, width, -1)
    return image[..., :-1], image[..., -1]


class _Tiles:
    """The Gaussians that reach alpha 1/255 in the image, camera by camera and nearest first,
    with their pixel boxes (as splatting's `_Footprints`), binned into 16x16 tiles; numpy
    arrays for the kernels."""

    def __init__(self, means2d, cov2d, opacities, depths, visible, width: int, height: int):
        from . import numba_kernels

        arrays = (t.detach().contiguous().numpy() for t in (means2d, cov2d, coverage_limit(opacities.detach()),
                                                             depths, visible))
        _set_threads()
        self.gauss, self.camera_starts, self.q_max, self.x0, self.x1, self.y0, self.y1 = numba_kernels.footprints(
            *arrays, width, height)
        self.num_cams, self.num_gauss, self.width, self.height = visible.shape[0], visible.shape[1], width, height
        self.tiles_x, self.tiles_y = -(-width // numba_kernels.TILE), -(-height // numba_kernels.TILE)
        self.offsets, self.entries = numba_kernels.bin_tiles(self.camera_starts, self.x0, self.x1, self.y0, self.y1,
                                                             self.num_cams, self.tiles_x, self.tiles_y)

    def arrays(self):
        return self.q_max, self.x0, self.x1, self.y0, self.y1, self.offsets, self.entries

    def longest_list(self) -> int:
        return int(np.diff(self.offsets).max()) if self.offsets.shape[0] > 1 else 0


class _NumbaComposite(torch.autograd.Function):
    """means2d (C,N,2), conics (C,N,3), opacities (N,), features (C,N,F) -> (P, F+1) weighted
    feature sums and, last, alpha (1 - T: their weights' sum up to rounding). Backward
    computes feature gradients only for features that need them."""

    @staticmethod
    def forward(ctx, tiles: _Tiles, keep_for_backward: bool, means2d: Tensor, conics: Tensor, opacities: Tensor,
                features: Tensor) -> Tensor:
        from . import numba_kernels

        # The footprints' rows in their own order, which the tile lists read in: one gather
        # here, then memory the kernels walk forwards instead of a random row per entry.
        arrays = [t.detach().numpy() for t in (means2d, conics, opacities, features)]  # any strides
        rows = np.empty((tiles.gauss.shape[0], 6 + features.shape[-1]), np.float32)
        _set_threads()
        numba_kernels.gather_rows(*arrays, tiles.gauss, tiles.camera_starts, rows)
        num_pixels, num_features = tiles.num_cams * tiles.height * tiles.width, rows.shape[1] - 6
        total = np.zeros((num_pixels, num_features + 1), np.float32)
        final_t = np.ones(num_pixels, np.float32)
        drawn = np.zeros(num_pixels, np.int32)
        tile_drawn = np.zeros(tiles.offsets.shape[0] - 1, np.int64)
        # Written up to each tile's last drawn entry, and only for a backward pass.
        drawn_lanes = np.empty((tiles.entries.shape[0] if keep_for_backward else 0, 2), np.int16)
        with _parallel_settings():
            numba_kernels.forward(rows, *tiles.arrays(), tiles.width, tiles.height, tiles.tiles_x, tiles.tiles_y,
                                  np.float32(ALPHA_MAX), TRANSMITTANCE_MIN, total, final_t, drawn, tile_drawn,
                                  drawn_lanes)
        if keep_for_backward:
            # Backward writes a gradient row per tile list entry up to the last one drawn.
            pair_offsets = np.concatenate([[0], np.cumsum(tile_drawn)])
            ctx.tiles, ctx.rows, ctx.final_t, ctx.drawn, ctx.pair_offsets = tiles, rows, final_t, drawn, pair_offsets
            ctx.drawn_lanes = drawn_lanes
        return torch.from_numpy(total)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_total: Tensor):
        from . import numba_kernels

        tiles, rows, pair_offsets = ctx.tiles, ctx.rows, ctx.pair_offsets
        feature_grads = ctx.needs_input_grad[5]
        num_cams, num_gauss = tiles.num_cams, tiles.num_gauss
        pair_grads = np.empty((pair_offsets[-1], rows.shape[1]), np.float32)
        grad_rows = np.zeros((num_cams * num_gauss, rows.shape[1]), np.float32)
        with _parallel_settings():
            numba_kernels.backward(rows, *tiles.arrays(), ctx.final_t, ctx.drawn, ctx.drawn_lanes,
                                   grad_total.to(torch.float32).contiguous().numpy(), tiles.width, tiles.height,
                                   tiles.tiles_x, tiles.tiles_y, np.float32(ALPHA_MAX), feature_grads,
                                   pair_offsets, pair_grads)
            numba_kernels.sum_pairs(pair_grads, pair_offsets, tiles.gauss, tiles.offsets, tiles.entries,
                                    tiles.tiles_x * tiles.tiles_y, grad_rows)
        # Views of the one array: the projection's backward reads them in place.
        grad_rows = torch.from_numpy(grad_rows).reshape(num_cams, num_gauss, -1)
        grads = (grad_rows[..., 0:2], grad_rows[..., 2:5], grad_rows[..., 5].sum(0), grad_rows[..., 6:])
        return (None, None) + tuple(g if wanted else None for g, wanted in zip(grads, ctx.needs_input_grad[2:]))


def _set_threads() -> None:
    """As many numba threads as torch uses."""
    import numba

    numba.set_num_threads(max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))


def _parallel_settings():
    """For the tile loops: torch's thread count, and tiles handed out one at a time rather
    than in one block per thread, since they differ wildly in cost."""
    import numba

    _set_threads()
    return numba.parallel_chunksize(1)
