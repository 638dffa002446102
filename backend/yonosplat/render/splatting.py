"""Front-to-back alpha compositing of projected Gaussians, vectorised over pixels.

Work is organised per *fragment*: one (Gaussian, pixel) pair where the Gaussian's alpha
reaches 1/255. Each Gaussian's fragments are found row by row by solving its ellipse
q <= 2 ln(255 o) for the pixel span, so no pixel outside it is evaluated. Fragments are
sorted by (pixel, depth), and the transmittance in front of each fragment is a segmented
cumulative product, computed as a cumulative sum of log(1 - alpha) in float64. This
gives exactly the 3DGS rule

    for each Gaussian of a pixel, nearest first:
        alpha = min(0.99, o * exp(-q / 2));  skip if alpha < 1/255
        if T * (1 - alpha) < 1e-4: stop
        C += T * alpha * c;  T *= 1 - alpha

without a Python loop over Gaussians or pixels: since T only decreases, "stop at the
first Gaussian that would push T below 1e-4" equals "drop every fragment whose
T-after is below 1e-4".

Two loops keep memory and work down, neither over Gaussians or pixels:
  * image rows are grouped into bands of whole 16-pixel tile rows so that one band's
    fragments fit a memory budget; with gradients on, each band is checkpointed, so
    backward memory is one band's worth, not the whole image's;
  * within a band, Gaussians are taken in depth slabs, and fragments on pixels whose
    transmittance already fell below 1e-4 are dropped (3DGS's early termination).
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from .projection import ALPHA_MAX, ALPHA_MIN

TILE_SIZE = 16
TRANSMITTANCE_MIN = 1e-4
# Fragments per band: about 150 bytes each while a band's backward graph is held.
DEFAULT_BAND_BUDGET = 4_000_000


def composite(means2d: Tensor, conics: Tensor, opacities: Tensor, features: Tensor, depths: Tensor,
              visible: Tensor, cov2d: Tensor, width: int, height: int,
              band_budget: int = DEFAULT_BAND_BUDGET) -> tuple[Tensor, Tensor]:
    """Composite C cameras' projected Gaussians.

    means2d (C,N,2), conics (C,N,3), opacities (N,), features (C,N,F), depths (C,N)
    (sort order only), visible (C,N), cov2d (C,N,3) (row extents only).
    Returns accumulated features (C,H,W,F) and alpha (C,H,W).
    """
    num_cams, num_gauss = visible.shape
    feat_dim = features.shape[-1]
    # Everything a fragment needs from its Gaussian, in one row, so that one gather (whose
    # backward is one index_add) serves all of it: mean (2), conic (3), opacity, features,
    # and a 1 that accumulates alpha (the sum of weights) alongside the features.
    packed = torch.cat([
        means2d, conics, opacities.expand(num_cams, num_gauss)[..., None], features,
        torch.ones_like(features[..., :1]),
    ], dim=-1).reshape(num_cams * num_gauss, 6 + feat_dim + 1)
    total = packed.new_zeros(num_cams * height * width, feat_dim + 1)
    with torch.no_grad():
        spans = _row_spans(means2d.detach(), conics.detach(), cov2d.detach(), opacities.detach(),
                           depths.detach(), visible, width, height)
    if spans is None:
        return _unflatten(total + 0 * packed.sum(), num_cams, height, width)

    bands = _plan_bands(spans, num_cams * height, band_budget)
    use_checkpoint = torch.is_grad_enabled() and packed.requires_grad and len(bands) > 1
    for band_start, band_stop in bands:
        band_spans = spans.in_rows(band_start, band_stop)
        if band_spans.count == 0:
            continue

        def run_band(rows, _spans=band_spans):
            return _composite_band(rows, _spans, width, height, total.shape[0])

        if use_checkpoint:
            total = total + checkpoint(run_band, packed, use_reentrant=False)
        else:
            total = total + run_band(packed)
    return _unflatten(total, num_cams, height, width)


def _unflatten(total: Tensor, num_cams: int, height: int, width: int) -> tuple[Tensor, Tensor]:
    image = total.reshape(num_cams, height, width, -1)
    return image[..., :-1], image[..., -1]


class _Spans:
    """Row spans of the Gaussians: for one Gaussian and one image row, the inclusive
    pixel range [x0, x1] where its alpha reaches 1/255 (the ellipse q <= 2 ln(255 o)).

    Rows are global: camera c's row y is c * H + y, so all cameras share one row axis.
    ``gauss`` are flat ids into the (C*N) projected arrays. Spans are listed nearest
    Gaussian first, so fragments generated from them come out in depth order.
    """

    def __init__(self, gauss, row, x0, x1):
        self.gauss, self.row, self.x0, self.x1 = gauss, row, x0, x1

    @property
    def count(self) -> int:
        return int(self.gauss.shape[0])

    def in_rows(self, start: int, stop: int) -> "_Spans":
        inside = ((self.row >= start) & (self.row < stop)).nonzero()[:, 0]
        return self.take(inside)

    def take(self, index: Tensor) -> "_Spans":
        # One gather of the four stacked columns (index_select is much faster than [] on CPU).
        return _Spans(*torch.stack([self.gauss, self.row, self.x0, self.x1]).index_select(1, index))


def _row_spans(means2d, conics, cov2d, opacities, depths, visible, width, height) -> _Spans | None:
    num_gauss = visible.shape[1]
    q_max = (2.0 * torch.log((opacities * 255.0).clamp_min(1e-20))).clamp_min(0.0).expand(visible.shape)
    ext_y = torch.sqrt(q_max * cov2d[..., 2].clamp_min(0))
    my = means2d[..., 1]
    # Rows whose pixel centre y + 0.5 lies within [my - ext_y, my + ext_y].
    y0 = torch.ceil(my - ext_y - 0.5).clamp(0, height)
    y1 = torch.floor(my + ext_y - 0.5).clamp(-1, height - 1)
    keep = visible & (q_max > 0) & torch.isfinite(means2d).all(-1) & (y0 <= y1)
    keep = keep & (means2d[..., 0] + torch.sqrt(q_max * cov2d[..., 0].clamp_min(0)) > 0)
    keep = keep & (means2d[..., 0] - torch.sqrt(q_max * cov2d[..., 0].clamp_min(0)) < width)
    gauss = keep.reshape(-1).nonzero()[:, 0]
    if gauss.numel() == 0:
        return None
    gauss = gauss[torch.argsort(depths.reshape(-1)[gauss], stable=True)]
    y0 = y0.reshape(-1)[gauss].long()
    counts = y1.reshape(-1)[gauss].long() - y0 + 1
    owner = torch.repeat_interleave(gauss, counts)
    first = torch.repeat_interleave(counts.cumsum(0) - counts, counts)
    y = y0.repeat_interleave(counts) + torch.arange(owner.shape[0], device=owner.device) - first
    # Solve a dx^2 + 2 b dx dy + c dy^2 <= q_max for dx on this row.
    a, b, c = conics.reshape(-1, 3).index_select(0, owner).unbind(-1)
    mx, my = means2d.reshape(-1, 2).index_select(0, owner).unbind(-1)
    dy = y.to(mx.dtype) + 0.5 - my
    disc = (a * q_max.reshape(-1).index_select(0, owner) - dy * dy * (a * c - b * b)).clamp_min(0)
    centre = mx - b * dy / a
    half = torch.sqrt(disc) / a
    x0 = torch.ceil(centre - half - 0.5).clamp(0, width).long()
    x1 = torch.floor(centre + half - 0.5).clamp(-1, width - 1).long()
    row = y + (owner // num_gauss) * height
    return _Spans(owner, row, x0, x1).take((x0 <= x1).nonzero()[:, 0])


def _plan_bands(spans: _Spans, num_rows: int, budget: int) -> list[tuple[int, int]]:
    """Split the stacked image rows into bands of whole tile rows, each holding at most
    ``budget`` fragments (a single tile row may exceed it)."""
    per_row = torch.zeros(num_rows, dtype=torch.int64, device=spans.row.device)
    per_row.index_add_(0, spans.row, spans.x1 - spans.x0 + 1)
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


def _composite_band(packed: Tensor, spans: _Spans, width: int, height: int, num_pixels: int) -> Tensor:
    """(num_pixels, F+1) weighted feature sums (last column: alpha) of one band.

    The band's spans are taken in depth slabs (contiguous runs of the depth-sorted spans,
    each slab twice the fragments of the previous one). The log-transmittance after each
    slab is carried to the next, and fragments on pixels already below the 1e-4
    transmittance are dropped before any work is done on them: the vectorised form of
    3DGS's early termination, exact because such fragments could never contribute.
    """
    log_t = packed.new_zeros(num_pixels, dtype=torch.float64)  # log transmittance so far
    out = packed.new_zeros(num_pixels, packed.shape[1] - 6)
    widths = spans.x1 - spans.x0 + 1
    for start, stop in _depth_slabs(widths):
        slab = _Spans(spans.gauss[start:stop], spans.row[start:stop], spans.x0[start:stop], spans.x1[start:stop])
        if start > 0:
            with torch.no_grad():
                slab, live = _drop_finished(slab, log_t.detach(), width)
            if slab.count == 0:
                break
        else:
            live = None
        contribution, slab_log_keep, pixel = _composite_slab(packed, slab, live, log_t, width, height)
        out = out + contribution
        log_t = log_t.index_add(0, pixel, slab_log_keep)
    return out


_LOG_T_MIN = float(torch.log(torch.tensor(TRANSMITTANCE_MIN, dtype=torch.float64)))
_FIRST_SLAB_FRAGMENTS = 1 << 18


def _depth_slabs(widths: Tensor) -> list[tuple[int, int]]:
    """Split depth-ordered spans into runs of growing fragment counts."""
    ends = widths.cumsum(0)
    total = int(ends[-1]) if ends.numel() else 0
    slabs, start, target = [], 0, _FIRST_SLAB_FRAGMENTS
    while start < widths.shape[0]:
        done_before = int(ends[start - 1]) if start > 0 else 0
        stop = int(torch.searchsorted(ends, done_before + target, right=True))
        stop = min(max(stop, start + 1), widths.shape[0])
        slabs.append((start, stop))
        start, target = stop, target * 2
    return slabs if total else []


def _drop_finished(slab: _Spans, log_t: Tensor, width: int) -> tuple[_Spans, Tensor]:
    """Remove spans all of whose pixels are finished (T < 1e-4); return the live mask too."""
    live = log_t >= _LOG_T_MIN
    live_before = torch.nn.functional.pad(live.to(torch.int32).cumsum(0), (1, 0))
    first = slab.row * width + slab.x0
    live_count = live_before.index_select(0, slab.row * width + slab.x1 + 1) - live_before.index_select(0, first)
    return slab.take((live_count > 0).nonzero()[:, 0]), live


def _composite_slab(packed, spans: _Spans, live, log_t, width, height):
    with torch.no_grad():
        widths = spans.x1 - spans.x0 + 1
        owner = torch.repeat_interleave(torch.arange(spans.count, device=widths.device), widths)
        first = torch.repeat_interleave(widths.cumsum(0) - widths, widths)
        frag_x = spans.x0.index_select(0, owner) + torch.arange(owner.shape[0], device=owner.device) - first
        frag_row = spans.row.index_select(0, owner)
        frag_gauss = spans.gauss.index_select(0, owner)
        pixel = frag_row * width + frag_x
        if live is not None:
            keep = live.index_select(0, pixel).nonzero()[:, 0]
            frag_gauss, frag_x, frag_row, pixel = torch.stack([frag_gauss, frag_x, frag_row, pixel]).index_select(1, keep)
        # Fragments come out nearest first; a stable sort by pixel keeps that order per pixel.
        key = pixel.int() if log_t.shape[0] < 2**31 else pixel
        order = torch.sort(key, stable=True).indices
        frag_gauss, frag_x, frag_row, pixel = torch.stack([frag_gauss, frag_x, frag_row, pixel]).index_select(1, order)
        is_first = torch.ones_like(pixel, dtype=torch.bool)
        is_first[1:] = pixel[1:] != pixel[:-1]
        first_index = is_first.nonzero()[:, 0]
        run_lengths = torch.diff(first_index, append=first_index.new_tensor([pixel.shape[0]]))
        # Pixel centres; rows are camera-stacked, so the image row is row mod height.
        pixel_x = frag_x.to(packed.dtype) + 0.5
        pixel_y = (frag_row % height).to(packed.dtype) + 0.5

    rows = packed.index_select(0, frag_gauss)
    mx, my, ca, cb, cc, opacity = rows[:, :6].unbind(-1)
    features = rows[:, 6:]
    dx = pixel_x - mx
    dy = pixel_y - my
    q = ca * dx * dx + 2 * cb * dx * dy + cc * dy * dy
    alpha = (opacity * torch.exp(-0.5 * q)).clamp_max(ALPHA_MAX)
    # Rounding at span ends may admit a fragment a hair under 1/255: skip it, as 3DGS does.
    alpha = alpha * (alpha.detach() >= ALPHA_MIN)
    log_keep = torch.log1p(-alpha).double()
    before = log_keep.cumsum(0) - log_keep  # sum of log(1 - alpha) of everything earlier
    segment_offset = before.index_select(0, first_index).repeat_interleave(run_lengths)
    log_before = before - segment_offset + log_t.index_select(0, pixel)
    trans_before = torch.exp(log_before).to(alpha.dtype)
    with torch.no_grad():
        contributes = trans_before * (1 - alpha) >= TRANSMITTANCE_MIN
    weight = alpha * trans_before * contributes
    values = weight[:, None] * features
    return values.new_zeros(log_t.shape[0], values.shape[1]).index_add(0, pixel, values), log_keep, pixel
