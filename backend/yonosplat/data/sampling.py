"""Choosing views from a sequence, as the paper's training recipe does (numpy only).

Context views: a random number V in [min, max]; a window of consecutive frames whose
length is drawn between the frame-gap bounds; within it, farthest point sampling on
camera centres, seeded with the window's first and last frames so the context spans the
window. Targets: frames from inside the context span, preferring frames that are not
context views.
"""

from __future__ import annotations

import numpy as np


def farthest_point_sampling(points: np.ndarray, count: int, seeds: list[int],
                            rng: np.random.Generator) -> list[int]:
    """Indices of ``count`` rows of ``points`` (N, 3), greedily maximising the distance to
    the ones already chosen, starting from ``seeds``. Ties (e.g. a camera that only
    rotates) are broken at random so the choice is not biased to early frames."""
    count = min(count, len(points))
    chosen = list(dict.fromkeys(seeds))[:count]
    distance = np.full(len(points), np.inf)
    for index in chosen:
        distance = np.minimum(distance, np.linalg.norm(points - points[index], axis=1))
    while len(chosen) < count:
        if not chosen:
            pick = int(rng.integers(len(points)))
        else:
            candidates = np.flatnonzero(distance >= distance.max() - 1e-9)
            candidates = candidates[~np.isin(candidates, chosen)]
            pick = int(rng.choice(candidates))
        chosen.append(pick)
        distance = np.minimum(distance, np.linalg.norm(points - points[pick], axis=1))
    return chosen


def sample_views(centres: np.ndarray, rng: np.random.Generator, num_context: int, num_targets: int,
                 min_gap: int, max_gap: int) -> tuple[np.ndarray, np.ndarray]:
    """(context frame indices sorted by time, target frame indices) for a sequence whose
    camera centres are ``centres`` (F, 3). The context spans between ``min_gap`` and
    ``max_gap`` frames (first to last), clipped to what the sequence has."""
    frames = len(centres)
    if frames < 2:
        raise ValueError("a sequence needs at least 2 frames to sample context views from")
    num_context = int(np.clip(num_context, 2, frames))
    low = int(np.clip(max(min_gap, num_context - 1), 1, frames - 1))
    high = int(np.clip(max_gap, low, frames - 1))
    gap = int(rng.integers(low, high + 1))
    start = int(rng.integers(0, frames - gap))
    window = np.arange(start, start + gap + 1)
    picked = farthest_point_sampling(centres[window], num_context, [0, len(window) - 1], rng)
    context = np.sort(window[picked])
    span = np.arange(context[0], context[-1] + 1)
    free = np.setdiff1d(span, context)
    pool = free if len(free) >= num_targets else span
    targets = rng.choice(pool, size=num_targets, replace=len(pool) < num_targets)
    return context, np.sort(targets)
