"""Codebooks for quantising formats (SOG): a 256-entry codebook of scalars, and a palette
of vectors found by k-means. numpy only (BLAS matrix products), so Blender can use it.

The scalar codebook is a weighted 1D k-means over a histogram of the values whose bins
follow the values' ranks as much as their spread, with each bin weighted by the square
root of its count, so sparse tails (large scales, saturated colours) still get entries.

The palette is Lloyd's k-means. For many points and many entries it runs in two levels:
a coarse k-means splits the points into cells, and each cell gets its share of the
entries and its own k-means, so a point is compared with the entries of its cell only.
"""

from __future__ import annotations

import numpy as np

CODEBOOK_SIZE = 256
_HISTOGRAM_BINS = 4096
_CHUNK_ROWS = 4096  # points per distance matrix block
# Above this many point-entry pairs per Lloyd step the palette is found in two levels.
_FLAT_PAIRS = 1 << 27


# ---------------------------------------------------------------------------------------- scalars

def scalar_codebook(values: np.ndarray, size: int = CODEBOOK_SIZE, iterations: int = 40) -> np.ndarray:
    """``size`` ascending float32 entries for the finite ``values`` (any shape)."""
    flat = np.sort(np.asarray(values, dtype=np.float64).ravel())
    flat = flat[np.isfinite(flat)]
    if len(flat) == 0:
        return np.zeros(size, dtype=np.float32)
    low, high = flat[0], flat[-1]
    if high - low < 1e-20:
        return np.full(size, low, dtype=np.float32)
    # Bin positions blend rank and value; the more the middle half is squeezed against the
    # whole range (outliers), the more the ranks count.
    n = len(flat)
    spread = (flat[(3 * n) // 4] - flat[n // 4]) / (high - low)
    rank_weight = min(0.999, max(0.5, 1.0 - spread))
    position = rank_weight * np.arange(n) / n + (1.0 - rank_weight) * (flat - low) / (high - low)
    bins = np.minimum((position * _HISTOGRAM_BINS).astype(np.int64), _HISTOGRAM_BINS - 1)
    counts = np.bincount(bins, minlength=_HISTOGRAM_BINS).astype(np.float64)
    sums = np.bincount(bins, weights=flat, minlength=_HISTOGRAM_BINS)
    filled = counts > 0
    centres, weights = sums[filled] / counts[filled], np.sqrt(counts[filled])
    if len(centres) <= size:
        entries = centres
    else:
        entries = _weighted_kmeans_1d(centres, weights, size, iterations)
    entries = np.sort(entries)
    return np.concatenate([entries, np.full(size - len(entries), entries[-1])]).astype(np.float32)


def _weighted_kmeans_1d(points: np.ndarray, weights: np.ndarray, size: int, iterations: int) -> np.ndarray:
    """Lloyd's k-means of sorted 1D ``points``: each cluster is a run between two midpoints."""
    cumulative = np.cumsum(weights)
    targets = (np.arange(size) + 0.5) / size * cumulative[-1]
    entries = points[np.minimum(np.searchsorted(cumulative, targets), len(points) - 1)]  # weighted quantiles
    for _ in range(iterations):
        entries = np.unique(entries)
        labels = np.searchsorted((entries[1:] + entries[:-1]) * 0.5, points)
        total = np.bincount(labels, weights=weights, minlength=len(entries))
        moments = np.bincount(labels, weights=weights * points, minlength=len(entries))
        used = total > 0
        updated = np.where(used, moments / np.where(used, total, 1.0), entries)
        if np.allclose(updated, entries, rtol=0, atol=1e-12):
            break
        entries = updated
    return entries


def nearest_entry(values: np.ndarray, codebook: np.ndarray) -> np.ndarray:
    """uint8 index of the nearest entry of an ascending ``codebook`` for each value."""
    midpoints = (codebook[1:].astype(np.float64) + codebook[:-1]) * 0.5
    return np.searchsorted(midpoints, values).astype(np.uint8)


# ---------------------------------------------------------------------------------------- vectors

def palette(points: np.ndarray, size: int, iterations: int = 10, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(entries (k, d) float32, labels (n,) int64) of a k-means palette of at most ``size``
    entries for (n, d) ``points``; with no more points than entries, each point is one."""
    points = np.ascontiguousarray(points, dtype=np.float32)
    n = len(points)
    if n <= size:
        return points.copy(), np.arange(n, dtype=np.int64)
    rng = np.random.default_rng(seed)
    if n * size <= _FLAT_PAIRS:
        return kmeans(points, size, iterations, rng)
    return _two_level_palette(points, size, iterations, rng)


def kmeans(points: np.ndarray, k: int, iterations: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Lloyd's k-means from ``k`` distinct random points; empty clusters restart at the
    points farthest from their entries."""
    n = len(points)
    entries = points[rng.choice(n, size=k, replace=False)].copy()
    labels, distances = nearest(points, entries)
    for _ in range(iterations):
        entries = _means(points, labels, entries, distances)
        labels, distances = nearest(points, entries)
    return entries, labels


def _means(points, labels, previous, distances) -> np.ndarray:
    k = len(previous)
    order = np.argsort(labels, kind="stable")
    counts = np.bincount(labels, minlength=k)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    used = counts > 0
    entries = previous.copy()
    if used.any():
        sums = np.add.reduceat(points[order].astype(np.float64), starts[used], axis=0)
        entries[used] = (sums / counts[used, None]).astype(np.float32)
    empty = np.flatnonzero(~used)
    if len(empty):
        farthest = np.argsort(distances)[::-1][: len(empty)]
        entries[empty[: len(farthest)]] = points[farthest]
    return entries


def nearest(points: np.ndarray, entries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index of the nearest entry, squared distance to it) for every point, in blocks of
    rows: |p - e|^2 = |p|^2 - 2 p.e + |e|^2 through one matrix product per block."""
    n = len(points)
    labels = np.empty(n, dtype=np.int64)
    distances = np.empty(n, dtype=np.float32)
    entry_norms = np.einsum("ij,ij->i", entries, entries)
    for start in range(0, n, _CHUNK_ROWS):
        block = points[start: start + _CHUNK_ROWS]
        scores = block @ entries.T
        scores *= -2.0
        scores += entry_norms
        best = np.argmin(scores, axis=1)
        labels[start: start + len(block)] = best
        distances[start: start + len(block)] = scores[np.arange(len(block)), best] + np.einsum("ij,ij->i", block, block)
    return labels, distances


def _two_level_palette(points, size, iterations, rng) -> tuple[np.ndarray, np.ndarray]:
    """Coarse cells, then a k-means in each. Comparing every point with C cells costs n C d;
    the k-means in the cells cost about iterations n (size / C) d; C = sqrt(iterations size)
    makes the two equal. Each cell gets entries in proportion to its points."""
    n = len(points)
    cells = int(np.clip(np.sqrt(iterations * size), 16, 1024))
    sample = points[rng.choice(n, size=min(n, cells * 64), replace=False)]
    coarse, _ = kmeans(sample, cells, iterations, rng)
    cell_of, _ = nearest(points, coarse)
    order = np.argsort(cell_of, kind="stable")
    counts = np.bincount(cell_of, minlength=cells)
    shares = _shares(counts, size)
    entries, labels = [], np.empty(n, dtype=np.int64)
    start, offset = 0, 0
    for cell in range(cells):
        members = order[start: start + counts[cell]]
        start += counts[cell]
        if len(members) == 0:
            continue
        local = points[members]
        if shares[cell] >= len(members):
            found, local_labels = local, np.arange(len(members))
        else:
            found, local_labels = kmeans(local, int(shares[cell]), iterations, rng)
        entries.append(found)
        labels[members] = local_labels + offset
        offset += len(found)
    return np.concatenate(entries).astype(np.float32), labels


def _shares(counts: np.ndarray, size: int) -> np.ndarray:
    """Entries per cell: in proportion to its points (largest remainders first), at least
    one for a non-empty cell, never more than its points, ``size`` in all."""
    counts = counts.astype(np.int64)
    ideal = counts * (size / max(1, counts.sum()))
    shares = np.minimum(np.maximum(np.floor(ideal).astype(np.int64), (counts > 0).astype(np.int64)), counts)
    while shares.sum() < size:
        open_cells = np.flatnonzero(shares < counts)
        if len(open_cells) == 0:
            break
        chosen = open_cells[np.argsort((shares - ideal)[open_cells])][: size - shares.sum()]
        shares[chosen] += 1
    while shares.sum() > size:
        crowded = np.flatnonzero(shares > 1)
        chosen = crowded[np.argsort((ideal - shares)[crowded])][: shares.sum() - size]
        shares[chosen] -= 1
    return shares
