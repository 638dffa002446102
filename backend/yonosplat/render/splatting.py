"""Front-to-back alpha compositing of projected Gaussians, vectorised over pixels.

Work is organised per *fragment*: one (Gaussian, pixel) pair inside the Gaussian's
bounding box whose alpha reaches 1/255. Fragments are sorted by (pixel, depth), and the
transmittance in front of each fragment is a segmented cumulative product, computed as
a cumulative sum of log(1 - alpha) in float64. This gives exactly the 3DGS rule

    for each Gaussian of a pixel, nearest first:
        alpha = min(0.99, o * exp(-q / 2));  skip if alpha < 1/255
        if T * (1 - alpha) < 1e-4: stop
        C += T * alpha * c;  T *= 1 - alpha

without a Python loop over Gaussians or pixels: since T only decreases, "stop at the
first Gaussian that would push T below 1e-4" equals "drop every fragment whose
T-after is below 1e-4".

Image rows are grouped into bands of whole 16-pixel tile rows so that the fragments of
one band fit a memory budget; with gradients enabled each band is checkpointed, so
backward memory is one band's worth, not the whole image's.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from .projection import ALPHA_MAX, ALPHA_MIN, pixel_extents

TILE_SIZE = 16
TRANSMITTANCE_MIN = 1e-4
# Candidate (Gaussian, pixel) pairs per band; about 40 bytes each while a band runs.
DEFAULT_BAND_BUDGET = 6_000_000


def composite(means2d: Tensor, conics: Tensor, opacities: Tensor, features: Tensor, depths: Tensor,
              visible: Tensor, cov2d: Tensor, width: int, height: int,
              band_budget: int = DEFAULT_BAND_BUDGET) -> tuple[Tensor, Tensor]:
    """Composite C cameras' projected Gaussians.

    means2d (C,N,2), conics (C,N,3), opacities (N,), features (C,N,F), depths (C,N)
    (sort order only), visible (C,N), cov2d (C,N,3) (bounding boxes only).
    Returns accumulated features (C,H,W,F) and alpha (C,H,W).
    """
    num_cams, num_gauss = visible.shape
    feat_dim = features.shape[-1]
    flat_means = means2d.reshape(-1, 2)
    flat_conics = conics.reshape(-1, 3)
    # One extra channel of ones accumulates the alpha (the sum of weights) alongside.
    flat_features = features.reshape(-1, feat_dim)
    flat_features = torch.cat([flat_features, torch.ones_like(flat_features[:, :1])], dim=-1)
    total = flat_features.new_zeros(num_cams * height * width, feat_dim + 1)
    with torch.no_grad():
        boxes = _pixel_boxes(means2d.detach(), cov2d.detach(), opacities.detach(), depths.detach(),
                             visible, width, height)
    if boxes is None:
        return _unflatten(total + 0 * flat_features.sum(), num_cams, height, width)

    bands = _plan_bands(boxes, num_cams * height, band_budget)
    needs_grad = any(t.requires_grad for t in (flat_means, flat_conics, opacities, flat_features))
    use_checkpoint = torch.is_grad_enabled() and needs_grad and len(bands) > 1
    for band_start, band_stop in bands:
        band_boxes = boxes.clipped_to_rows(band_start, band_stop)
        if band_boxes.count == 0:
            continue

        def run_band(m, c, o, f, _boxes=band_boxes):
            return _composite_band(m, c, o, f, _boxes, num_gauss, width, height, total.shape[0])

        if use_checkpoint:
            total = total + checkpoint(run_band, flat_means, flat_conics, opacities, flat_features,
                                       use_reentrant=False)
        else:
            total = total + run_band(flat_means, flat_conics, opacities, flat_features)
    return _unflatten(total, num_cams, height, width)


def _unflatten(total: Tensor, num_cams: int, height: int, width: int) -> tuple[Tensor, Tensor]:
    image = total.reshape(num_cams, height, width, -1)
    return image[..., :-1], image[..., -1]


class _Boxes:
    """Inclusive pixel bounding boxes of the Gaussians that can touch a pixel.

    Rows are global: camera c's row y is c * H + y, so all cameras share one row axis.
    ``gauss`` are flat ids into the (C*N) projected arrays; ``rank`` orders the boxes by depth.
    """

    def __init__(self, gauss, x0, x1, row0, row1, rank, num_ranks):
        self.gauss, self.x0, self.x1, self.row0, self.row1, self.rank = gauss, x0, x1, row0, row1, rank
        self.num_ranks = num_ranks

    @property
    def count(self) -> int:
        return int(self.gauss.shape[0])

    def clipped_to_rows(self, start: int, stop: int) -> "_Boxes":
        inside = (self.row0 < stop) & (self.row1 >= start)
        return _Boxes(self.gauss[inside], self.x0[inside], self.x1[inside], self.row0[inside].clamp_min(start),
                      self.row1[inside].clamp_max(stop - 1), self.rank[inside], self.num_ranks)


def _pixel_boxes(means2d, cov2d, opacities, depths, visible, width, height) -> _Boxes | None:
    ext_x, ext_y = pixel_extents(cov2d, opacities[None, :])
    mx, my = means2d[..., 0], means2d[..., 1]
    # Pixel j is covered when its centre j + 0.5 lies within [mx - ext, mx + ext].
    x0 = torch.ceil(mx - ext_x - 0.5).clamp(0, width)
    x1 = torch.floor(mx + ext_x - 0.5).clamp(-1, width - 1)
    y0 = torch.ceil(my - ext_y - 0.5).clamp(0, height)
    y1 = torch.floor(my + ext_y - 0.5).clamp(-1, height - 1)
    keep = visible & (ext_x > 0) & (ext_y > 0) & torch.isfinite(mx) & torch.isfinite(my)
    keep = keep & (x0 <= x1) & (y0 <= y1)
    gauss = keep.reshape(-1).nonzero()[:, 0]
    if gauss.numel() == 0:
        return None
    row_offset = (gauss // visible.shape[1]) * height
    rank = torch.empty_like(gauss)
    rank[torch.argsort(depths.reshape(-1)[gauss])] = torch.arange(gauss.shape[0], device=gauss.device)
    return _Boxes(
        gauss,
        x0.reshape(-1)[gauss].long(),
        x1.reshape(-1)[gauss].long(),
        y0.reshape(-1)[gauss].long() + row_offset,
        y1.reshape(-1)[gauss].long() + row_offset,
        rank,
        int(gauss.shape[0]),
    )


def _plan_bands(boxes: _Boxes, num_rows: int, budget: int) -> list[tuple[int, int]]:
    """Split the stacked image rows into bands of whole tile rows, each holding at most
    ``budget`` candidate fragments (a single tile row may exceed it)."""
    widths = boxes.x1 - boxes.x0 + 1
    per_row = torch.zeros(num_rows + 1, dtype=torch.int64, device=widths.device)
    per_row.index_add_(0, boxes.row0, widths)
    per_row.index_add_(0, boxes.row1 + 1, -widths)
    per_row = per_row.cumsum(0)[:num_rows]
    padded = torch.nn.functional.pad(per_row, (0, (-num_rows) % TILE_SIZE))
    per_tile_row = padded.reshape(-1, TILE_SIZE).sum(1).tolist()
    bands, start, acc = [], 0, 0
    for index, count in enumerate(per_tile_row):
        if acc and acc + count > budget:
            bands.append((start, index * TILE_SIZE))
            start, acc = index * TILE_SIZE, 0
        acc += count
    bands.append((start, num_rows))
    return bands


def _composite_band(means, conics, opacities, features, boxes: _Boxes, num_gauss, width, height, num_pixels):
    with torch.no_grad():
        owner, frag_x, frag_row = _enumerate_fragments(boxes)
        frag_gauss = boxes.gauss[owner]
        frag_y = frag_row % height
        alpha = _alpha(means, conics, opacities, frag_gauss, frag_x, frag_y, num_gauss)
        kept = (alpha >= ALPHA_MIN).nonzero()[:, 0]
        owner, frag_gauss, frag_x, frag_y, frag_row = owner[kept], frag_gauss[kept], frag_x[kept], frag_y[kept], frag_row[kept]
        pixel = frag_row * width + frag_x
        # Sort by pixel, nearest Gaussian first.
        # Ranks run over all boxes, not just this band's: the key multiplier is the total.
        order = torch.argsort(pixel * boxes.num_ranks + boxes.rank[owner])
        frag_gauss, frag_x, frag_y, pixel = frag_gauss[order], frag_x[order], frag_y[order], pixel[order]
        first = torch.ones_like(pixel, dtype=torch.bool)
        first[1:] = pixel[1:] != pixel[:-1]
        positions = torch.arange(pixel.shape[0], device=pixel.device)
        segment_start = torch.where(first, positions, torch.zeros_like(positions)).cummax(0).values

    alpha = _alpha(means, conics, opacities, frag_gauss, frag_x, frag_y, num_gauss)
    log_keep = torch.log1p(-alpha).double()
    before = log_keep.cumsum(0) - log_keep  # sum of log(1 - alpha) of everything earlier
    trans_before = torch.exp(before - before[segment_start]).to(alpha.dtype)
    with torch.no_grad():
        contributes = trans_before * (1 - alpha) >= TRANSMITTANCE_MIN
    weight = alpha * trans_before * contributes
    values = weight[:, None] * features[frag_gauss]
    return values.new_zeros(num_pixels, values.shape[1]).index_add(0, pixel, values)


def _enumerate_fragments(boxes: _Boxes):
    """Every (box, pixel) pair: box index, x and global row."""
    widths = boxes.x1 - boxes.x0 + 1
    counts = widths * (boxes.row1 - boxes.row0 + 1)
    owner = torch.repeat_interleave(torch.arange(boxes.count, device=counts.device), counts)
    starts = counts.cumsum(0) - counts
    local = torch.arange(owner.shape[0], device=owner.device) - starts[owner]
    w = widths[owner]
    return owner, boxes.x0[owner] + local % w, boxes.row0[owner] + local // w


def _alpha(means, conics, opacities, frag_gauss, frag_x, frag_y, num_gauss):
    """alpha = min(0.99, o * exp(-q / 2)) at the pixel centres of the fragments."""
    m = means[frag_gauss]
    c = conics[frag_gauss]
    dx = frag_x.to(m.dtype) + 0.5 - m[:, 0]
    dy = frag_y.to(m.dtype) + 0.5 - m[:, 1]
    q = c[:, 0] * dx * dx + 2 * c[:, 1] * dx * dy + c[:, 2] * dy * dy
    return (opacities[frag_gauss % num_gauss] * torch.exp(-0.5 * q)).clamp_max(ALPHA_MAX)
