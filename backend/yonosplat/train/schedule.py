"""Schedules that depend only on the step number: the learning-rate factor and the
mix-forcing probability of aggregating Gaussians with ground-truth context poses."""

from __future__ import annotations

import math


def lr_factor(step: int, total_steps: int, warmup_steps: int, final_factor: float = 0.0) -> float:
    """Multiplier of the base learning rate at ``step`` (0-based).

    Linear warm-up from ~0 to 1 over ``warmup_steps``, then cosine decay to ``final_factor``
    at ``total_steps``. The first step already gets a small non-zero rate so that a one-step
    run still moves the weights.
    """
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    decay_steps = max(1, total_steps - warmup_steps)
    progress = min(1.0, max(0.0, (step - warmup_steps) / decay_steps))
    return final_factor + (1.0 - final_factor) * 0.5 * (1.0 + math.cos(math.pi * progress))


def gt_pose_probability(step: int, t_start: int, t_end: int, final: float) -> float:
    """Mix-forcing: probability of using ground-truth context poses at ``step``.

    1 until ``t_start``, linear down to ``final`` at ``t_end``, ``final`` afterwards.
    """
    if not 0.0 <= final <= 1.0:
        raise ValueError(f"--gt-final must lie in [0, 1], got {final}")
    if t_end < t_start:
        raise ValueError(f"--t-end ({t_end}) must not come before --t-start ({t_start})")
    if step <= t_start:
        return 1.0
    if step >= t_end:
        return final
    return 1.0 + (final - 1.0) * (step - t_start) / (t_end - t_start)
