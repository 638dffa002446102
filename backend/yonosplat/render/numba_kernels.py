"""Numba kernels of the compiled CPU compositor; numba_rasterizer.py is their torch front end.

The rule is splatting.py's, evaluated one 16x16 tile of one camera at a time:

* `footprints`: the same Gaussians, pixel boxes and depth order as splatting's _Footprints;
* `bin_tiles`: each Gaussian is listed on every tile its box touches, nearest first;
* a Gaussian covers the pixels of its box where q <= q_max = 2 ln(255 o) (alpha >= 1/255),
  with q = a dx^2 + 2 b dx dy + c dy^2 in splatting's float32 operations and order (`_q`),
  so that both draw exactly the same pixels;
* per pixel, front to back: alpha = min(0.99, o exp(-q/2)), and the pixel stops at the
  first Gaussian that would leave T < 1e-4.

Each Gaussian is evaluated on a run of whole tile rows ("lanes": the tile's 256 pixels,
row-major): in forward, the rows of its box that still hold a live pixel; in backward,
the lanes forward drew it on. A run is walked by branch-free loops (in forward, one per
block of 8 lanes inside the box's columns), which LLVM turns into SIMD code. That is why
the exponential (`_exp_half`) is written out (a call to the C library's expf keeps a loop
scalar), why selections are products with 0/1 factors, why lane indices
are unsigned (no negative-index check), and why forward counts entries in float32 (integer
arithmetic on a loaded value let LLVM turn the store into a masked one, slow on AMD CPUs;
float32 counts are exact while a tile's list is shorter than MAX_TILE_LIST).
The loops' speed depends on their longest chain of dependent operations, which runs
through the exponential, so `_exp_half` keeps that chain short.

Forward keeps T in float32, negated once a pixel has stopped, and records the lanes it
drew each list entry on: in a dense reconstruction many entries reached are drawn nowhere
(on the demo's, they hold a quarter of the lanes), and backward skips them. Backward walks
each pixel's list back to front, recovering T in front of each Gaussian as
T_after / (1 - alpha) as the CUDA rasterizers do, and writes one gradient row per (tile,
Gaussian) pair, so that threads never add into the same row; `sum_pairs` adds them up per
Gaussian.
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba import prange
from numba.core import cgutils, types
from numba.extending import intrinsic

TILE = 16  # the kernels rely on it: >> 4 for // TILE, and two 8-lane blocks per tile row
LANES = TILE * TILE
# Forward counts list entries in float32, exact below 2^24; longer lists go to splatting.py.
MAX_TILE_LIST = 1 << 24
# How often (in list entries) a tile re-checks which of its rows still have live pixels.
_LIVE_CHECK = 8
# How many list entries ahead forward and backward ask for a Gaussian's rows (`_prefetch`);
# the loops with less work per row (footprints, gather_rows, sum_pairs) ask 2 or 4 times as far.
_PREFETCH = 8
# Forward's per-lane state lives in one float32 buffer per tile, a section of LANES values
# each: pixel centres x and y, T, this entry's weights, entry counts. Offsets are unsigned,
# as lane indices are (see the module docstring).
_X, _Y, _T, _W, _N = (np.uint64(i * LANES) for i in range(5))


def _jit(parallel: bool = False, fastmath=False):
    """njit with an on-disk cache of the compiled code, or without one where no cache
    folder is writable (numba raises at decoration then)."""
    def decorate(function):
        options = dict(parallel=parallel, fastmath=fastmath, error_model="numpy")
        try:
            return numba.njit(cache=True, **options)(function)
        except RuntimeError:
            return numba.njit(cache=False, **options)(function)
    return decorate


@intrinsic
def _prefetch(typingctx, array, index):
    """A hint to the CPU to bring array[index] (an integer or a tuple of integers, at most
    one per dimension, missing trailing ones taken as 0) into cache.

    A tile list's rows are in increasing order but far apart (each tile holds a few of the
    camera's Gaussians), too far for the hardware prefetcher: on the demo's lists, about a
    tenth of forward's time was the first load of each entry's row. Asked for _PREFETCH
    entries ahead, the row is there when the entry comes. Other loops gather rows in random
    order and use it too."""
    indices = list(index) if isinstance(index, types.BaseTuple) else [index]
    if not (isinstance(array, types.Array) and len(indices) <= array.ndim and
            all(isinstance(i, types.Integer) for i in indices)):
        return None  # a typing error for anything but integer indices into an array
    def codegen(context, builder, signature, args):
        array_type, index_type = signature.args
        data = context.make_array(array_type)(context, builder, args[0])
        if isinstance(index_type, types.BaseTuple):
            values, value_types = cgutils.unpack_tuple(builder, args[1]), list(index_type)
        else:
            values, value_types = [args[1]], [index_type]
        indices = [context.cast(builder, v, t, types.intp) for v, t in zip(values, value_types)]
        indices += [context.get_constant(types.intp, 0)] * (array_type.ndim - len(indices))
        pointer = cgutils.get_item_pointer(context, builder, array_type, data, indices, wraparound=False)
        byte_pointer = ir.IntType(8).as_pointer()
        int32 = ir.IntType(32)
        function = builder.module.declare_intrinsic(
            "llvm.prefetch", [byte_pointer], fnty=ir.FunctionType(ir.VoidType(), [byte_pointer, int32, int32, int32]))
        # read, keep in all cache levels, data cache
        builder.call(function, [builder.bitcast(pointer, byte_pointer), int32(0), int32(3), int32(1)])
        return context.get_dummy_value()
    return types.void(array, index), codegen


@_jit(parallel=True)
def footprints(means2d, cov2d, q_of, depths, visible, width, height):
    """splatting._Footprints.of, compiled: the Gaussians whose alpha reaches 1/255 in the
    image, with the pixel box of their ellipse q <= q_max (q_of (N,), from
    splatting.coverage_limit), computed in float32 as splatting computes it; camera by
    camera, each camera's nearest first (a stable sort,
    ties in index order: within a camera, splatting's order). Returns flat ids c * N + n,
    where each camera's run starts (C + 1), q_max, box columns x0..x1 and rows y0..y1 (the
    camera's own). Cameras are independent, so each thread takes whole cameras."""
    num_cams, num_gauss = visible.shape
    half = np.float32(0.5)
    kept = np.empty((num_cams * num_gauss, 5), np.int64)  # n, x0, x1, y0, y1; camera c from row c * N
    counts = np.zeros(num_cams, np.int64)
    for cam in prange(num_cams):
        row = cam * num_gauss
        for n in range(num_gauss):
            q_max = q_of[n]
            mx, my = means2d[cam, n, 0], means2d[cam, n, 1]
            if not (visible[cam, n] and q_max > np.float32(0.0) and np.isfinite(mx) and np.isfinite(my)):
                continue
            ext_x = np.sqrt(q_max * max(cov2d[cam, n, 0], np.float32(0.0)))
            ext_y = np.sqrt(q_max * max(cov2d[cam, n, 2], np.float32(0.0)))
            x0 = min(max(np.ceil(mx - ext_x - half), np.float32(0.0)), np.float32(width))
            x1 = min(max(np.floor(mx + ext_x - half), np.float32(-1.0)), np.float32(width - 1))
            y0 = min(max(np.ceil(my - ext_y - half), np.float32(0.0)), np.float32(height))
            y1 = min(max(np.floor(my + ext_y - half), np.float32(-1.0)), np.float32(height - 1))
            if x0 <= x1 and y0 <= y1:
                kept[row, 0] = n
                kept[row, 1], kept[row, 2], kept[row, 3], kept[row, 4] = x0, x1, y0, y1
                row += 1
        counts[cam] = row - cam * num_gauss
    starts = np.zeros(num_cams + 1, np.int64)
    for cam in range(num_cams):
        starts[cam + 1] = starts[cam] + counts[cam]
    count = starts[num_cams]
    gauss, q_max_sorted = np.empty(count, np.int64), np.empty(count, np.float32)
    x0s, x1s, y0s, y1s = np.empty(count, np.int64), np.empty(count, np.int64), np.empty(count, np.int64), \
        np.empty(count, np.int64)
    bits = depths.view(np.uint32)
    for cam in prange(num_cams):
        first = cam * num_gauss
        keys = np.empty(counts[cam], np.uint32)
        for i in range(counts[cam]):
            key = bits[cam, kept[first + i, 0]]  # mapped so that unsigned order is float order
            keys[i] = key ^ np.uint32(0xFFFFFFFF) if key >> np.uint32(31) else key | np.uint32(0x80000000)
        order = _radix_argsort(keys)
        for i in range(counts[cam]):
            if i + 2 * _PREFETCH < counts[cam]:  # rows in depth order: random in memory
                _prefetch(kept, first + order[i + 2 * _PREFETCH])
            j, out = first + order[i], starts[cam] + i
            gauss[out] = cam * num_gauss + kept[j, 0]
            x0s[out], x1s[out], y0s[out], y1s[out] = kept[j, 1], kept[j, 2], kept[j, 3], kept[j, 4]
            q_max_sorted[out] = q_of[kept[j, 0]]
    return gauss, starts, q_max_sorted, x0s, x1s, y0s, y1s


@_jit()
def _radix_argsort(keys):
    """Stable argsort of uint32 keys: four passes over their bytes, least significant first."""
    count = keys.shape[0]
    histograms = np.zeros((4, 257), np.int64)
    for i in range(count):
        for d in range(4):
            histograms[d, ((keys[i] >> np.uint32(8 * d)) & np.uint32(255)) + 1] += 1
    order = np.arange(count)
    keys_out, order_out = np.empty_like(keys), np.empty_like(order)
    for d in range(4):
        histogram = histograms[d]
        for b in range(256):
            histogram[b + 1] += histogram[b]
        shift = np.uint32(8 * d)
        for i in range(count):
            bucket = (keys[i] >> shift) & np.uint32(255)
            keys_out[histogram[bucket]] = keys[i]
            order_out[histogram[bucket]] = order[i]
            histogram[bucket] += 1
        keys, keys_out, order, order_out = keys_out, keys, order_out, order
    return order


@_jit(parallel=True)
def bin_tiles(starts, x0, x1, y0, y1, num_cams, tiles_x, tiles_y):
    """Tile lists in CSR form: entries[offsets[t]:offsets[t + 1]] are the Gaussians (indices
    into the per-Gaussian arrays, camera c's at starts[c]..starts[c + 1], nearest first)
    whose pixel box touches tile t. Tiles are numbered camera by camera, row by row; rows
    y0, y1 are the camera's own. Each thread takes whole cameras: their tiles are disjoint."""
    num_tiles = num_cams * tiles_x * tiles_y
    offsets = np.zeros(num_tiles + 1, np.int64)
    for c in prange(num_cams):
        for k in range(starts[c], starts[c + 1]):
            for ty in range(y0[k] >> 4, (y1[k] >> 4) + 1):  # >> 4: // TILE, for these non-negative rows
                row = (c * tiles_y + ty) * tiles_x + 1
                for tx in range(x0[k] >> 4, (x1[k] >> 4) + 1):
                    offsets[row + tx] += 1
    for t in range(num_tiles):
        offsets[t + 1] += offsets[t]
    entries = np.empty(offsets[num_tiles], np.int32)
    fill = offsets[:num_tiles].copy()
    for c in prange(num_cams):
        for k in range(starts[c], starts[c + 1]):  # nearest first, so every tile's list is too
            for ty in range(y0[k] >> 4, (y1[k] >> 4) + 1):
                row = (c * tiles_y + ty) * tiles_x
                for tx in range(x0[k] >> 4, (x1[k] >> 4) + 1):
                    entries[fill[row + tx]] = k
                    fill[row + tx] += 1
    return offsets, entries


@_jit(fastmath={'contract'})
def _exp_half(q):
    """exp(-q / 2) in float32 for q >= 0, to 2e-7 relative, branch-free: 2^-k e^r with k the
    integer nearest q / (2 ln 2) and a degree-7 polynomial for e^r, |r| <= ln(2) / 2. q is
    clamped to [0, 20]; beyond that alpha is under 1/255 for any opacity up to e^4.4.

    Its dependency chain is short because that chain bounds the lane loops: adding 1.5 * 2^23
    rounds to the integer k and leaves it in the low bits, Estrin's scheme evaluates the
    polynomial 4 operations deep where Horner's rule takes 7, and 2^-k is written into the
    exponent bits."""
    q = min(max(q, np.float32(0.0)), np.float32(20.0))
    magic = np.float32(12582912.0)  # 1.5 * 2^23
    t = q * np.float32(-0.7213475204444817) + magic  # -q / (2 ln 2), rounded, plus magic
    kf = t - magic
    # r = -q / 2 - k ln 2, with ln 2 in two parts: k times the first is exact
    r = q * np.float32(-0.5) - kf * np.float32(0.693145751953125) - kf * np.float32(1.4286067653302226e-06)
    r2 = r * r
    low = (np.float32(1.0) + r) + r2 * (np.float32(0.5) + r * np.float32(1.0 / 6.0))
    high = (np.float32(1.0 / 24.0) + r * np.float32(1.0 / 120.0)) + \
        r2 * (np.float32(1.0 / 720.0) + r * np.float32(1.0 / 5040.0))
    e = low + (r2 * r2) * high
    k = np.float32(t).view(np.int32) - np.int32(0x4B400000)  # the bits of t less those of magic
    scale = np.int32((k + np.int32(127)) << np.int32(23)).view(np.float32)  # 2^k: its exponent bits
    return e * scale


@_jit()
def _q(dx, dy, a, b2, c):
    """q = a dx^2 + 2 b dx dy + c dy^2 at offset (dx, dy) from the mean (b2 = 2 b), in
    float32 operations in splatting's order and without fused multiply-adds, so that the
    test q <= q_max decides every pixel as splatting does."""
    return a * dx * dx + b2 * dx * dy + c * dy * dy


@_jit(fastmath={'contract'})
def _alpha(q, opacity, alpha_max):
    """alpha = min(alpha_max, o exp(-q / 2)), in float32."""
    return min(opacity * _exp_half(q), alpha_max)


@_jit()
def _tile_lanes(tile, tiles_x, tiles_y, width, height):
    """A tile's camera and pixel box, and its lanes' pixel centres (x + 0.5, y + 0.5)."""
    per_cam = tiles_x * tiles_y
    cam = tile // per_cam
    ty = (tile - cam * per_cam) // tiles_x
    tx = tile - cam * per_cam - ty * tiles_x
    px0, py0 = tx * TILE, ty * TILE
    xs = np.empty(LANES, np.float32)
    ys = np.empty(LANES, np.float32)
    for p in range(LANES):
        xs[p] = np.float32(px0 + p % TILE) + np.float32(0.5)
        ys[p] = np.float32(py0 + p // TILE) + np.float32(0.5)
    return cam, px0, min(px0 + TILE, width) - 1, py0, min(py0 + TILE, height) - 1, xs, ys


@_jit()
def _lane_range(k, x0, x1, y0, y1, px0, px1, py0, py1, row_first, row_last, trans):
    """Lanes for forward to evaluate Gaussian k on: a run from the first to the last pixel
    of its box in the tile, limited to rows row_first..row_last, then to the first and last
    of those where the box holds a pixel that has not stopped (T > 0), and widened to whole
    blocks of 8 lanes (one SIMD register), as unsigned numbers so that indexing needs no
    negative-index check; empty (first >= end) when no such row is left. The scan for live
    pixels ends at the first one, so it is short wherever the box is live; where it is not,
    it saves a whole run. Its lanes all lie in rows of the box, but it holds lanes left and
    right of the box too: the loop over it tests each lane's column (`_box_columns`)."""
    r0 = max(y0[k] - py0, row_first)
    r1 = min(y1[k] - py0, row_last)
    c0 = max(x0[k], px0) - px0
    c1 = min(x1[k], px1) - px0
    while r0 <= r1 and not _any_live(trans, r0, c0, c1):
        r0 += 1
    while r1 > r0 and not _any_live(trans, r1, c0, c1):
        r1 -= 1
    if r0 > r1 or c0 > c1:
        return np.uint64(0), np.uint64(0)
    return np.uint64((r0 * TILE + c0) // 8 * 8), np.uint64((r1 * TILE + c1) // 8 * 8 + 8)


@_jit()
def _box_columns(k, x0, x1):
    """Gaussian k's box columns as bounds on pixel centres x: left, right. (The runs keep to
    the box's rows, so that is the whole box test; it matters where rounding puts a pixel
    just outside the box at q <= q_max, which splatting never visits.)"""
    half = np.float32(0.5)
    return np.float32(x0[k]) + half, np.float32(x1[k]) + half


@_jit(parallel=True, fastmath={'contract'})
def forward(packed, q_maxes, x0, x1, y0, y1, offsets, entries, width, height, tiles_x, tiles_y,
            alpha_max, t_min, total, final_t, drawn, tile_drawn, drawn_lanes):
    """packed (K, 6+F) rows (mx, my, a, b, c, opacity, features) of the footprints, in their
    order (nearest first, as the tile lists read them) -> per pixel of all cameras,
    written into the outputs: summed features and alpha total (P, F+1; alpha as 1 - T, as
    gsplat writes it: the weights' sum up to float32 rounding, without accumulating a
    column), final transmittance
    final_t (P,) and drawn (P,), the number of entries of the pixel's tile list up to the
    last Gaussian drawn on it; per tile, tile_drawn, the largest of its pixels' drawn; per
    list entry up to the last one drawn, drawn_lanes (E, 2): the first lane it was drawn on
    and one past the last (equal where none), so that backward evaluates only those (a
    render that will not be differentiated passes an empty array and skips this).

    Each entry is evaluated on the rows of its box that still hold a live pixel, and
    skipped where none does: in a finished region of a dense reconstruction, most are. Its
    run is walked in blocks of 8 lanes, half tile rows, and the blocks outside the box's
    columns are skipped (on the demo's lists, 13 % of the lanes). A block is a loop of
    constant length 8 over one buffer of per-lane state, at constant distances from each
    other: LLVM turns it into SIMD code without runtime checks that the arrays overlap
    (with separate arrays, such checks before each block cost more than the skipping saves).

    The outputs are allocated by the caller: numba would fill new arrays in parallel loops,
    and those would take the chunk size of 1 meant for the tiles (one element per chunk)."""
    num_features = packed.shape[1] - 6
    t_min32 = np.float32(t_min)
    record = drawn_lanes.shape[0] > 0
    for tile in prange(offsets.shape[0] - 1):
        cam, px0, px1, py0, py1, xs, ys = _tile_lanes(tile, tiles_x, tiles_y, width, height)
        lane = _forward_lanes(xs, ys, px1 - px0, py1 - py0)
        trans, weights, last = lane[_T:_T + LANES], lane[_W:_W + LANES], lane[_N:_N + LANES]
        acc = np.zeros((num_features, LANES), np.float32)
        row_first, row_last = 0, py1 - py0  # rows that may still have live pixels
        start, stop = offsets[tile], offsets[tile + 1]
        for e in range(start, stop):
            if (e - start) % _LIVE_CHECK == 0:
                row_first, row_last = _live_rows(trans)
                if row_first > row_last:  # every pixel of the tile has stopped
                    break
            if e + _PREFETCH < stop:
                ahead = entries[e + _PREFETCH]
                _prefetch(packed, ahead)
                _prefetch(q_maxes, ahead)
                _prefetch(x0, ahead)
                _prefetch(x1, ahead)
                _prefetch(y0, ahead)
                _prefetch(y1, ahead)
            k = entries[e]
            first, end = _lane_range(k, x0, x1, y0, y1, px0, px1, py0, py1, row_first, row_last, trans)
            if record:
                drawn_lanes[e, 0], drawn_lanes[e, 1] = 0, 0
            if first >= end:
                continue
            mx, my, a, b2, c, opacity = packed[k, 0], packed[k, 1], packed[k, 2], np.float32(2.0) * packed[k, 3], \
                packed[k, 4], packed[k, 5]
            q_max = q_maxes[k]
            left, right = _box_columns(k, x0, x1)
            index = np.float32(e - start + 1)
            # The run's blocks of 8 lanes are half tile rows; those outside the box's columns
            # only get zero weights.
            half_first = np.uint64((max(x0[k], px0) - px0) >> 3)
            half_last = np.uint64((min(x1[k], px1) - px0) >> 3)
            for block in range(first >> np.uint64(3), end >> np.uint64(3)):
                base = block << np.uint64(3)
                half = block & np.uint64(1)
                if half < half_first or half > half_last:
                    for j in range(8):
                        lane[_W + base + np.uint64(j)] = np.float32(0.0)
                    continue
                for j in range(8):
                    p = base + np.uint64(j)
                    x = lane[_X + p]
                    q = _q(x - mx, lane[_Y + p] - my, a, b2, c)
                    alpha = _alpha(q, opacity, alpha_max)
                    t = lane[_T + p]
                    after = t * (np.float32(1.0) - alpha)
                    drawn_here = (q <= q_max) & (t > np.float32(0.0)) & (x >= left) & (x <= right)
                    # Selections as arithmetic with 0/1 factors (exact): a Python "if" here
                    # would become masked stores, which are slow.
                    use = np.float32(drawn_here & (after >= t_min32))
                    stop_here = np.float32(drawn_here & (after < t_min32))
                    lane[_W + p] = use * alpha * t
                    lane[_T + p] = use * after + (np.float32(1.0) - use) * (np.float32(1.0) - np.float32(2.0) * stop_here) * t
                    count = lane[_N + p]
                    lane[_N + p] = count + use * (index - count)
            if record:
                drawn_lanes[e, 0], drawn_lanes[e, 1] = _nonzero_span(weights, first, end)
            for f in range(num_features):
                value = packed[k, 6 + f]
                for p in range(first, end):
                    acc[f, p] += weights[p] * value
        for p in range(LANES):
            x, y = px0 + p % TILE, py0 + p // TILE
            if x <= px1 and y <= py1:
                pixel = (cam * height + y) * width + x
                for f in range(num_features):
                    total[pixel, f] = acc[f, p]
                final_t[pixel] = abs(trans[p])
                total[pixel, num_features] = np.float32(1.0) - final_t[pixel]  # sum of the weights, up to rounding
                drawn[pixel] = np.int32(last[p])
        tile_drawn[tile] = np.int64(last.max())


@_jit()
def _forward_lanes(xs, ys, columns, rows):
    """Forward's per-lane state buffer (sections _X, _Y, _T, _W, _N) at the start of a tile:
    T is 1, or -1 (stopped) on lanes beyond the image's columns..rows (tile-relative)."""
    lane = np.zeros(5 * LANES, np.float32)
    for p in range(LANES):
        lane[_X + np.uint64(p)] = xs[p]
        lane[_Y + np.uint64(p)] = ys[p]
        outside = p % TILE > columns or p // TILE > rows
        lane[_T + np.uint64(p)] = np.float32(-1.0) if outside else np.float32(1.0)
    return lane


@_jit()
def _live_rows(trans):
    """First and last tile row with a pixel that has not stopped (first > last: none)."""
    first, last = TILE, -1
    for r in range(TILE):
        for j in range(TILE):
            if trans[r * TILE + j] > np.float32(0.0):
                first = min(first, r)
                last = r
                break
    return first, last


@_jit()
def _any_live(trans, row, c0, c1):
    """Whether tile row `row` has a pixel in columns c0..c1 that has not stopped."""
    for j in range(c0, c1 + 1):
        if trans[row * TILE + j] > np.float32(0.0):
            return True
    return False


@_jit()
def _nonzero_span(values, first, end):
    """The first index in first..end with a non-zero value and one past the last (0, 0: none),
    as int32 minima and maxima, which vectorise."""
    low, high = np.int32(LANES), np.int32(-1)
    for p in range(first, end):
        nonzero = values[p] != np.float32(0.0)
        lane = np.int32(p)
        low = min(low, lane if nonzero else np.int32(LANES))
        high = max(high, lane if nonzero else np.int32(-1))
    if high < 0:
        return np.int32(0), np.int32(0)
    return low, high + np.int32(1)


@_jit(fastmath={"reassoc"})
def _sum_terms(terms, first, end, out, row):
    """out[row, :6] = terms[:6, first:end].sum(1), added in any order, so that LLVM keeps a
    partial sum per SIMD lane. In float32: over at most 256 lanes that is well inside the
    gradients' tolerance, and lighter on the backward pass than float64 sums."""
    s0 = s1 = s2 = s3 = s4 = s5 = np.float32(0.0)
    for p in range(first, end):
        s0 += terms[0, p]
        s1 += terms[1, p]
        s2 += terms[2, p]
        s3 += terms[3, p]
        s4 += terms[4, p]
        s5 += terms[5, p]
    out[row, 0], out[row, 1], out[row, 2], out[row, 3], out[row, 4], out[row, 5] = s0, s1, s2, s3, s4, s5


@_jit(fastmath={"reassoc"})
def _dot(u, u_row, v, v_row, first, end):
    """(u[u_row, first:end] * v[v_row, first:end]).sum(), added in any order, in float32."""
    total = np.float32(0.0)
    for p in range(first, end):
        total += u[u_row, p] * v[v_row, p]
    return total


@_jit(parallel=True, fastmath={'contract'})
def backward(packed, q_maxes, x0, x1, y0, y1, offsets, entries, final_t, drawn, drawn_lanes, grad_total, width,
             height, tiles_x, tiles_y, alpha_max, feature_grads, pair_offsets, pair_grads):
    """Gradients of the loss with respect to packed's rows (forward's, in footprint order),
    one row per tile list entry that was drawn somewhere (tile t's entry i: row
    pair_offsets[t] + i), written into pair_grads (allocated by the caller, as in forward;
    every row is written, so it need not be zeroed), given the gradient grad_total (P, F+1)
    with respect to forward's total; each entry on the lanes forward drew it on (drawn_lanes,
    widened to blocks of 8). Without feature_grads the feature columns are left at zero (pose
    alignment moves cameras past fixed colours). Per pixel, back to front:

        dL/dc_i = w_i g,    dL/dalpha_i = T_i (c_i . g) - (sum over j > i of w_j (c_j . g)) / (1 - alpha_i)

    with w = alpha T and the alpha column counted as a feature equal to 1."""
    num_features = packed.shape[1] - 6
    for tile in prange(offsets.shape[0] - 1):
        cam, px0, px1, py0, py1, xs, ys = _tile_lanes(tile, tiles_x, tiles_y, width, height)
        trans = np.ones(LANES, np.float32)
        later = np.zeros(LANES, np.float32)  # sum of w_j (c_j . g) behind, so far
        last = np.zeros(LANES, np.int32)
        grad_pixel = np.zeros((num_features + 1, LANES), np.float32)
        # Per lane, for the current Gaussian: c . g, then its gradient terms (mx, my, a, b, c,
        # opacity, weight).
        colour_dot = np.zeros(LANES, np.float32)
        terms = np.zeros((7, LANES), np.float32)
        for p in range(LANES):
            x, y = px0 + p % TILE, py0 + p // TILE
            if x <= px1 and y <= py1:
                pixel = (cam * height + y) * width + x
                trans[p] = final_t[pixel]
                last[p] = drawn[pixel]
                for f in range(num_features + 1):
                    grad_pixel[f, p] = grad_total[pixel, f]
        start = offsets[tile]
        for e in range(start + last.max() - 1, start - 1, -1):
            index = np.int32(e - start)  # the entry is drawn on lanes whose last > index
            if e - _PREFETCH >= start:
                ahead = entries[e - _PREFETCH]
                _prefetch(packed, ahead)
                _prefetch(q_maxes, ahead)
                _prefetch(x0, ahead)
                _prefetch(x1, ahead)
            k = entries[e]
            first = np.uint64(drawn_lanes[e, 0]) // np.uint64(8) * np.uint64(8)
            end = (np.uint64(drawn_lanes[e, 1]) + np.uint64(7)) // np.uint64(8) * np.uint64(8)
            if first >= end:  # drawn nowhere: a zero row
                for column in range(pair_grads.shape[1]):
                    pair_grads[pair_offsets[tile] + index, column] = np.float32(0.0)
                continue
            mx, my, a, b, c, opacity = packed[k, 0], packed[k, 1], packed[k, 2], packed[k, 3], packed[k, 4], \
                packed[k, 5]
            b2 = np.float32(2.0) * b
            q_max = q_maxes[k]
            left, right = _box_columns(k, x0, x1)
            for p in range(first, end):
                colour_dot[p] = grad_pixel[num_features, p]
            for f in range(num_features):
                value = packed[k, 6 + f]
                for p in range(first, end):
                    colour_dot[p] += value * grad_pixel[f, p]
            for p in range(first, end):
                x = xs[p]
                dx, dy = x - mx, ys[p] - my
                q = _q(dx, dy, a, b2, c)
                alpha32 = _alpha(q, opacity, alpha_max)
                use = (q <= q_max) & (last[p] > index) & (x >= left) & (x <= right)
                one = np.float32(1.0)
                alpha = np.float32(use) * alpha32  # 0 where not drawn: no change, no gradient
                inverse_keep = one / (one - alpha)
                t = trans[p] * inverse_keep  # T in front of this Gaussian
                trans[p] = t
                weight = alpha * t
                uncapped = np.float32(alpha32 < alpha_max)  # the cap has no gradient
                grad_alpha = uncapped * (t * colour_dot[p] - later[p] * inverse_keep)
                later[p] += weight * colour_dot[p]
                # alpha = o exp(-q / 2), q = a dx^2 + 2 b dx dy + c dy^2, dx = x - mx.
                grad_q = np.float32(-0.5) * grad_alpha * alpha
                terms[0, p] = np.float32(-2.0) * grad_q * (a * dx + b * dy)
                terms[1, p] = np.float32(-2.0) * grad_q * (b * dx + c * dy)
                terms[2, p] = grad_q * dx * dx
                terms[3, p] = np.float32(2.0) * grad_q * dx * dy
                terms[4, p] = grad_q * dy * dy
                terms[5, p] = grad_alpha * alpha / opacity
                terms[6, p] = weight
            pair = pair_offsets[tile] + index
            _sum_terms(terms, first, end, pair_grads, pair)
            for f in range(num_features):
                pair_grads[pair, 6 + f] = _dot(terms, 6, grad_pixel, f, first, end) if feature_grads else \
                    np.float32(0.0)


@_jit(parallel=True)
def gather_rows(means2d, conics, opacities, features, gauss, camera_starts, out):
    """The compositor's rows (K, 6+F) of the footprints, in their order: out[i] = mean (2),
    conic (3), opacity, features of footprint i, Gaussian n of camera c where gauss[i] = c N + n
    (camera c's footprints at camera_starts[c]..camera_starts[c + 1]), from means2d (C,N,2),
    conics (C,N,3), opacities (N,) and features (C,N,F) (any strides). The footprints are
    in depth order, so the rows are asked for ahead."""
    num_gauss, num_features = opacities.shape[0], features.shape[2]
    for c in range(camera_starts.shape[0] - 1):
        first, end = camera_starts[c], camera_starts[c + 1]
        for i in prange(first, end):
            if i + 4 * _PREFETCH < end:
                ahead = gauss[i + 4 * _PREFETCH] - c * num_gauss
                _prefetch(means2d, (c, ahead))
                _prefetch(conics, (c, ahead))
                _prefetch(opacities, ahead)
                if num_features > 0:
                    _prefetch(features, (c, ahead))
            n = gauss[i] - c * num_gauss
            out[i, 0], out[i, 1] = means2d[c, n, 0], means2d[c, n, 1]
            out[i, 2], out[i, 3], out[i, 4] = conics[c, n, 0], conics[c, n, 1], conics[c, n, 2]
            out[i, 5] = opacities[n]
            for f in range(num_features):
                out[i, 6 + f] = features[c, n, f]


@_jit(parallel=True)
def sum_pairs(pair_grads, pair_offsets, gauss, offsets, entries, tiles_per_cam, grad_rows):
    """Add backward's gradient rows into the rows (c N + n, zeroed by the caller) of their
    Gaussians: grad_rows (C*N, 6+F), columns as gather_rows'. Tiles are numbered camera by
    camera and each camera has its own rows, so cameras are independent."""
    for cam in prange((offsets.shape[0] - 1) // tiles_per_cam):
        for tile in range(cam * tiles_per_cam, (cam + 1) * tiles_per_cam):
            count = pair_offsets[tile + 1] - pair_offsets[tile]
            for i in range(count):
                if i + 2 * _PREFETCH < count:  # the rows of entries ahead, which are in random order
                    _prefetch(gauss, entries[offsets[tile] + i + 2 * _PREFETCH])
                if i + _PREFETCH < count:
                    _prefetch(grad_rows, gauss[entries[offsets[tile] + i + _PREFETCH]])
                g = gauss[entries[offsets[tile] + i]]
                for column in range(grad_rows.shape[1]):
                    grad_rows[g, column] += pair_grads[pair_offsets[tile] + i, column]
