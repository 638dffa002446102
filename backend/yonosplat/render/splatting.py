"""Front-to-back alpha compositing of projected Gaussians, vectorised over pixels.

Work is organised per *fragment*: one (Gaussian, pixel) pair where the Gaussian's alpha
reaches 1/255, that is q <= q_max = 2 ln(255 o) with q = a dx^2 + 2 b dx dy + c dy^2
(`coverage_limit`). The test is on q, computed in fixed float32 operations, rather than on
alpha, whose exp differs in its last bits between implementations: so the compiled
rasterizer draws exactly the same pixels. Each Gaussian's candidate pixels are found row
by row by solving its ellipse for the pixel span (widened by a pixel against rounding, so
few pixels outside it are evaluated). Fragments are sorted by pixel (stably, so each
pixel's fragments stay nearest first), and the transmittance in front of each fragment is
a segmented cumulative product, computed as a cumulative sum of log(1 - alpha) in
float64. This gives exactly the 3DGS rule

    for each Gaussian of a pixel, nearest first, where q <= q_max (alpha >= 1/255):
        alpha = min(0.99, o * exp(-q / 2))
        if T * (1 - alpha) < 1e-4: stop
        C += T * alpha * c;  T *= 1 - alpha

without a Python loop over Gaussians or pixels: since T only decreases, "stop at the
first Gaussian that would push T below 1e-4" equals "drop every fragment whose
T-after is below 1e-4", so the kept fragments of a pixel are always a prefix of its list.

Gaussians are taken in depth slabs (runs of the depth-sorted Gaussians of growing size).
Before a slab is expanded, the Gaussians, then the row spans, then the fragments that lie
only on pixels whose transmittance already fell below 1e-4 are dropped: the vectorised
form of 3DGS's early termination. The only Python loop is over slabs.

The backward pass is written by hand (`_Composite`), as in the CUDA rasterizers:
forward keeps only each contributing fragment's Gaussian, pixel, alpha and
transmittance (16 bytes), and backward uses

    dC/dalpha_i = T_i c_i - (sum over later fragments j of the pixel of w_j c_j) / (1 - alpha_i)

with w = alpha T, instead of recording an autograd graph over millions of fragments.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .projection import ALPHA_MAX, ALPHA_MIN

TRANSMITTANCE_MIN = 1e-4
_LOG_T_MIN = float(torch.log(torch.tensor(TRANSMITTANCE_MIN, dtype=torch.float64)))
# Depth slabs start small (the nearest layer already finishes many pixels) and double up to
# a cap that bounds the memory of one slab's temporaries (about 100 bytes per fragment).
_FIRST_SLAB_FRAGMENTS = 1 << 18
MAX_SLAB_FRAGMENTS = 1 << 19


def coverage_limit(opacities: Tensor) -> Tensor:
    """q_max = 2 ln(255 o), clamped at 0: a Gaussian covers the pixels where q <= q_max,
    where its alpha o exp(-q / 2) reaches 1/255 (ALPHA_MIN). Every rasterizer takes it from
    here, so that all of them compare q with the same float32 numbers."""
    return (2.0 * torch.log((opacities * 255.0).clamp_min(1e-20))).clamp_min(0.0)  # 255 = 1 / ALPHA_MIN


def composite(means2d: Tensor, conics: Tensor, opacities: Tensor, features: Tensor, depths: Tensor,
              visible: Tensor, cov2d: Tensor, width: int, height: int) -> tuple[Tensor, Tensor]:
    """Composite C cameras' projected Gaussians.

    means2d (C,N,2), conics (C,N,3), opacities (N,), features (C,N,F), depths (C,N)
    (sort order only), visible (C,N), cov2d (C,N,3) (extents only).
    Returns accumulated features (C,H,W,F) and alpha (C,H,W).
    """
    num_cams, num_gauss = visible.shape
    # Everything a fragment needs from its Gaussian, in one row, so one gather serves it:
    # mean (2), conic (3), opacity and features.
    packed = torch.cat([means2d, conics, opacities.expand(num_cams, num_gauss)[..., None], features],
                       dim=-1).reshape(num_cams * num_gauss, 6 + features.shape[-1])
    with torch.no_grad():
        footprints = _Footprints.of(means2d.detach(), cov2d.detach(), opacities.detach(), depths.detach(),
                                    visible, width, height)
    if footprints is None:
        total = packed.new_zeros(num_cams * height * width, features.shape[-1] + 1) + 0 * packed.sum()
    else:
        keep_for_backward = torch.is_grad_enabled() and packed.requires_grad  # no-grad renders keep nothing
        total = _Composite.apply(packed, footprints, width, height, num_cams * height * width, keep_for_backward)
    image = total.reshape(num_cams, height, width, -1)
    return image[..., :-1], image[..., -1]


class _Footprints:
    """The Gaussians that reach alpha 1/255 somewhere in the image, nearest first, with the
    pixel box of their alpha ellipse q <= q_max = 2 ln(255 o).

    Rows are global (camera c's row y is c * H + y), so all cameras share one pixel axis;
    ``gauss`` are flat ids into the (C*N) projected arrays. ``fragments`` estimates each
    one's pixel count (the ellipse's area, at most its box in the image), to size the slabs.
    """

    def __init__(self, gauss, q_max, x0, x1, y0, y1, fragments):
        self.gauss, self.q_max, self.x0, self.x1, self.y0, self.y1 = gauss, q_max, x0, x1, y0, y1
        self.fragments = fragments

    @classmethod
    def of(cls, means2d, cov2d, opacities, depths, visible, width, height) -> "_Footprints | None":
        num_cams, num_gauss = visible.shape
        q_max = coverage_limit(opacities).expand(visible.shape)
        ext_x = torch.sqrt(q_max * cov2d[..., 0].clamp_min(0))
        ext_y = torch.sqrt(q_max * cov2d[..., 2].clamp_min(0))
        mx, my = means2d.unbind(-1)
        # Pixels whose centre (x + 0.5, y + 0.5) lies within the ellipse's bounding box.
        x0 = torch.ceil(mx - ext_x - 0.5).clamp(0, width)
        x1 = torch.floor(mx + ext_x - 0.5).clamp(-1, width - 1)
        y0 = torch.ceil(my - ext_y - 0.5).clamp(0, height)
        y1 = torch.floor(my + ext_y - 0.5).clamp(-1, height - 1)
        keep = visible & (q_max > 0) & torch.isfinite(means2d).all(-1) & (x0 <= x1) & (y0 <= y1)
        gauss = keep.reshape(-1).nonzero()[:, 0]
        if gauss.numel() == 0:
            return None
        gauss = gauss[torch.argsort(depths.reshape(-1)[gauss], stable=True)]
        # int32 ids halve the memory traffic of every later gather and make sorting faster.
        index_type = torch.int32 if num_cams * max(num_gauss, height * width) < 2**31 else torch.int64
        camera_row = (torch.arange(num_cams, device=gauss.device) * height)[:, None].expand(num_cams, num_gauss)
        x0, x1, y0, y1 = (t.reshape(-1)[gauss].to(index_type) for t in (x0, x1, y0 + camera_row, y1 + camera_row))
        det = (cov2d[..., 0] * cov2d[..., 2] - cov2d[..., 1] ** 2).clamp_min(0)
        # The ellipse's area, but never more than its box inside the image: a splat near the
        # camera can have an ellipse of billions of pixels, and an unclipped estimate gave
        # each such splat a slab of its own (thousands of slabs, each a Python iteration).
        rows, cols = (y1 - y0 + 1).to(det.dtype), (x1 - x0 + 1).to(det.dtype)
        area = torch.minimum((torch.pi * q_max * det.sqrt()).reshape(-1)[gauss] + rows, rows * cols)
        return cls(gauss.to(index_type), q_max.reshape(-1)[gauss], x0, x1, y0, y1, area)

    def slice(self, begin: int, end: int) -> "_Footprints":
        return _Footprints(*(t[begin:end] for t in self._columns()))

    def take(self, index: Tensor) -> "_Footprints":
        return _Footprints(*(t.index_select(0, index) for t in self._columns()))

    def _columns(self):
        return self.gauss, self.q_max, self.x0, self.x1, self.y0, self.y1, self.fragments

    def drop_finished(self, live: Tensor, width: int) -> "_Footprints":
        """Remove the Gaussians whose whole box lies on finished pixels (T < 1e-4)."""
        table = torch.nn.functional.pad(live.reshape(-1, width).to(torch.int32).cumsum(0).cumsum(1), (1, 0, 1, 0))
        flat = table.reshape(-1)
        stride = width + 1
        top, bottom = self.y0 * stride, (self.y1 + 1) * stride
        left, right = self.x0, self.x1 + 1
        live_count = (flat.index_select(0, bottom + right) - flat.index_select(0, top + right)
                      - flat.index_select(0, bottom + left) + flat.index_select(0, top + left))
        return self.take((live_count > 0).nonzero()[:, 0])

    def row_spans(self, packed: Tensor, width: int, height: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(gauss, start, length, q_max): for each Gaussian and row of its box, the pixel run
        [start, start + length) (flat pixel ids) that holds its pixels at q <= q_max: the
        ellipse solved for x, a pixel wider on each side than the solution (its rounding is
        coarser than q's), within the box; nearest first."""
        counts = self.y1 - self.y0 + 1
        total = int(counts.sum())
        first = counts.cumsum(0) - counts
        owner = torch.repeat_interleave(torch.arange(counts.shape[0], device=counts.device), counts,
                                        output_size=total)
        row = torch.repeat_interleave(self.y0 - first, counts, output_size=total)
        row += torch.arange(total, dtype=row.dtype, device=row.device)
        gauss = self.gauss.index_select(0, owner)
        # Solve a dx^2 + 2 b dx dy + c dy^2 <= q_max for dx on this row.
        mx, my, a, b, c = packed[:, :5].index_select(0, gauss).unbind(-1)
        q_max = self.q_max.index_select(0, owner)
        dy = (row % height).to(mx.dtype) + 0.5 - my
        disc = (a * q_max - dy * dy * (a * c - b * b)).clamp_min(0)
        centre = mx - b * dy / a
        half = torch.sqrt(disc) / a
        box_x0, box_x1 = (t.index_select(0, owner) for t in (self.x0, self.x1))
        x0 = torch.maximum(torch.ceil(centre - half - 1.5).clamp(0, width).to(row.dtype), box_x0)
        x1 = torch.minimum(torch.floor(centre + half + 0.5).clamp(-1, width - 1).to(row.dtype), box_x1)
        nonempty = (x0 <= x1).nonzero()[:, 0]
        start = row * width + x0
        return tuple(t.index_select(0, nonempty) for t in (gauss, start, x1 - x0 + 1, q_max))


def _depth_slabs(fragments: Tensor) -> list[tuple[int, int]]:
    """Split depth-ordered Gaussians into runs of growing (estimated) fragment counts, capped."""
    ends = fragments.cumsum(0)
    slabs, start, target = [], 0, _FIRST_SLAB_FRAGMENTS
    while start < fragments.shape[0]:
        done_before = float(ends[start - 1]) if start > 0 else 0.0
        stop = int(torch.searchsorted(ends, torch.tensor(done_before + target, dtype=ends.dtype), right=True))
        stop = min(max(stop, start + 1), fragments.shape[0])
        slabs.append((start, stop))
        start, target = stop, min(2 * target, MAX_SLAB_FRAGMENTS)
    return slabs


class _Composite(torch.autograd.Function):
    """packed (C*N, 6+F) Gaussian rows -> (P, F+1) weighted feature sums (last column: alpha)."""

    @staticmethod
    def forward(ctx, packed: Tensor, footprints: _Footprints, width: int, height: int, num_pixels: int,
                keep_for_backward: bool) -> Tensor:
        log_t = torch.zeros(num_pixels, dtype=torch.float64, device=packed.device)  # log T so far, per pixel
        num_features = packed.shape[1] - 6
        total = packed.new_zeros(num_features + 1, num_pixels)  # column-major: one index_add per column
        kept = []  # per slab: (gauss, pixel, alpha, transmittance) of its contributing fragments
        for begin, end in _depth_slabs(footprints.fragments):
            slab = footprints.slice(begin, end)
            live = None
            if begin > 0:
                live = log_t >= _LOG_T_MIN
                if not bool(live.any()):  # every pixel is finished: nothing behind can show
                    break
                slab = slab.drop_finished(live, width)
                if slab.gauss.shape[0] == 0:
                    continue
            fragments = _slab_fragments(packed, slab.row_spans(packed, width, height), live, log_t, width, height)
            if fragments is None:
                continue
            gauss, pixel, alpha, trans, log_keep = fragments
            # Every fragment darkens its pixel's log_t, so finished pixels show as finished;
            # only those that leave T >= 1e-4 behind are drawn (a prefix of each pixel's list).
            log_t.index_add_(0, pixel, log_keep)
            contributes = (trans * (1 - alpha) >= TRANSMITTANCE_MIN).nonzero()[:, 0]
            if contributes.shape[0] < pixel.shape[0]:
                gauss, pixel = gauss.index_select(0, contributes), pixel.index_select(0, contributes)
                alpha, trans = alpha.index_select(0, contributes), trans.index_select(0, contributes)
            weight = alpha * trans
            features = packed[:, 6:].index_select(0, gauss)
            for column in range(num_features):
                total[column].index_add_(0, pixel, features[:, column] * weight)
            total[num_features].index_add_(0, pixel, weight)
            if keep_for_backward:
                kept.append((gauss, pixel, alpha, trans))
        ctx.kept, ctx.width, ctx.height = kept, width, height
        ctx.save_for_backward(packed)
        return total.t()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_total: Tensor):
        packed, = ctx.saved_tensors
        # Column-major gradient rows (one index_add per column is several times faster than
        # a row-wise index_add on CPU): mx, my, conic a, b, c, opacity, then the features.
        grad_packed = torch.zeros_like(packed.t())
        grad_total = grad_total.contiguous()
        # Sum of w_j (c_j . g) over the fragments of later slabs, per pixel.
        later = torch.zeros(grad_total.shape[0], dtype=torch.float64, device=packed.device)
        for gauss, pixel, alpha, trans in reversed(ctx.kept):
            rows = packed.index_select(0, gauss)
            grad_pixel = grad_total.index_select(0, pixel)
            features = rows[:, 6:]
            grad_colour = (features * grad_pixel[:, :-1]).sum(1) + grad_pixel[:, -1]  # c_i . g
            weight = alpha * trans
            contribution = (weight * grad_colour).double()
            # Exclusive suffix sum of contributions within each pixel's run of this slab.
            inclusive = contribution.cumsum(0)
            after = inclusive.index_select(0, _run_ends(pixel)) - inclusive + later.index_select(0, pixel)
            later.index_add_(0, pixel, contribution)
            grad_alpha = trans * grad_colour - after.to(alpha.dtype) / (1 - alpha)
            grad_alpha = grad_alpha * (alpha < ALPHA_MAX)  # the cap has no gradient
            # alpha = o G with G = exp(-q / 2), q = a dx^2 + 2 b dx dy + c dy^2, dx = x - mx.
            mx, my, ca, cb, cc, opacity = rows[:, :6].unbind(-1)
            dx, dy = _pixel_offsets(pixel, mx, my, ctx.width, ctx.height)
            grad_q = -0.5 * grad_alpha * alpha
            columns = [-2 * grad_q * (ca * dx + cb * dy), -2 * grad_q * (cb * dx + cc * dy),
                       grad_q * dx * dx, 2 * grad_q * dx * dy, grad_q * dy * dy, grad_alpha * alpha / opacity]
            columns += [weight * grad_pixel[:, k] for k in range(features.shape[1])]
            for index, column in enumerate(columns):
                grad_packed[index].index_add_(0, gauss, column)
        return grad_packed.t(), None, None, None, None, None


def _drop_finished_spans(spans, live: Tensor):
    """Remove the spans all of whose pixels are finished (T < 1e-4)."""
    _, start, length, _ = spans
    live_before = torch.nn.functional.pad(live.to(torch.int32).cumsum(0), (1, 0))
    live_count = live_before.index_select(0, start + length) - live_before.index_select(0, start)
    keep = (live_count > 0).nonzero()[:, 0]
    return tuple(t.index_select(0, keep) for t in spans)


def _slab_fragments(packed, spans, live, log_t, width, height):
    """Expand a slab's row spans into fragments at q <= q_max on live pixels, sorted by
    pixel (nearest first within a pixel): (gauss, pixel, alpha, transmittance in front,
    log(1 - alpha)), or None when there are none."""
    if live is not None:
        spans = _drop_finished_spans(spans, live)
    span_gauss, span_start, span_length, span_q_max = spans
    total = int(span_length.sum())
    if total == 0:
        return None
    run_first = span_length.cumsum(0) - span_length
    gauss = torch.repeat_interleave(span_gauss, span_length, output_size=total)
    q_max = torch.repeat_interleave(span_q_max, span_length, output_size=total)
    pixel = torch.repeat_interleave(span_start - run_first, span_length, output_size=total)
    pixel += torch.arange(total, dtype=pixel.dtype, device=pixel.device)
    mx, my, ca, cb, cc, opacity = packed[:, :6].index_select(0, gauss).unbind(-1)
    dx, dy = _pixel_offsets(pixel, mx, my, width, height)
    q = ca * dx * dx + 2 * cb * dx * dy + cc * dy * dy  # in this order: the compiled kernels' _q
    keep = q <= q_max
    if live is not None:
        keep &= live.index_select(0, pixel)
    keep = keep.nonzero()[:, 0]
    if keep.shape[0] == 0:
        return None
    # Fragments come out nearest first; a stable sort by pixel keeps that order per pixel.
    pixel, order = torch.sort(pixel.index_select(0, keep), stable=True)
    keep = keep.index_select(0, order)
    gauss, q, opacity = gauss.index_select(0, keep), q.index_select(0, keep), opacity.index_select(0, keep)
    alpha = (opacity * torch.exp(-0.5 * q)).clamp_max(ALPHA_MAX)
    log_keep = torch.log1p(-alpha.double())
    before = log_keep.cumsum(0) - log_keep  # sum of log(1 - alpha) of everything earlier
    run_start = _run_starts(pixel)
    log_before = before - before.index_select(0, run_start) + log_t.index_select(0, pixel)
    return gauss, pixel, alpha, torch.exp(log_before).to(alpha.dtype), log_keep


def _pixel_offsets(pixel: Tensor, mx: Tensor, my: Tensor, width: int, height: int) -> tuple[Tensor, Tensor]:
    """Pixel centre minus the Gaussian's mean; rows are camera-stacked, so y is row mod height."""
    row = torch.div(pixel, width, rounding_mode="floor")
    dx = (pixel - row * width).to(mx.dtype) + 0.5 - mx
    dy = (row % height).to(my.dtype) + 0.5 - my
    return dx, dy


def _run_starts(sorted_keys: Tensor) -> Tensor:
    """For each element of a sorted array, the index of the first element with its key."""
    is_first = torch.ones_like(sorted_keys, dtype=torch.bool)
    is_first[1:] = sorted_keys[1:] != sorted_keys[:-1]
    index = torch.arange(sorted_keys.shape[0], dtype=sorted_keys.dtype, device=sorted_keys.device)
    return torch.cummax(torch.where(is_first, index, 0), 0).values


def _run_ends(sorted_keys: Tensor) -> Tensor:
    """For each element of a sorted array, the index of the last element with its key."""
    count = sorted_keys.shape[0]
    return count - 1 - _run_starts(sorted_keys.flip(0)).flip(0)

