"""What a training run writes besides checkpoints: RUN/metrics.jsonl, RUN/loss.png and the
validation grids RUN/val/step_XXXXXX.png. Only rank 0 calls these.

metrics.jsonl is rewritten whole through ``atomic_write`` at each log step, so a crash never
leaves a half-written row; the rows are small (a 150k-step run logged every 10 steps is a
few MB).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from PIL import Image

from ..core.arrays import to_uint8
from ..io.atomic import atomic_write


class MetricsLog:
    """Rows of logged numbers, kept in memory and mirrored to ``path``."""

    def __init__(self, path: Path, rows: list[dict] | None = None):
        self.path = Path(path)
        self.rows = list(rows or [])

    @classmethod
    def resume(cls, path: Path, up_to_step: int) -> "MetricsLog":
        """Read an existing log, keeping only rows up to the resumed step (later rows belong
        to steps that are about to be recomputed)."""
        rows = []
        if Path(path).exists():
            for line in Path(path).read_text().splitlines():
                if line.strip():
                    row = json.loads(line)
                    if row.get("step", math.inf) <= up_to_step:
                        rows.append(row)
        return cls(path, rows)

    def append(self, row: dict) -> None:
        self.rows.append(row)
        self.flush()

    def flush(self) -> None:
        with atomic_write(self.path, "w") as handle:
            for row in self.rows:
                handle.write(json.dumps(row) + "\n")


def plot_losses(rows: list[dict], path: Path) -> None:
    """Loss and its parts against step, log-scaled, written as a PNG; without matplotlib (an
    optional dependency: the 'plot' extra) there is no plot, and metrics.jsonl holds the numbers."""
    if not rows:
        return
    try:
        import matplotlib
    except ImportError:
        return

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in rows]
    parts = [k for k in rows[-1] if k == "loss" or k.startswith("loss_")]
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    for key in parts:
        values = [r.get(key, float("nan")) for r in rows]
        if any(v is not None and v > 0 for v in values):
            ax.plot(steps, values, label=key, linewidth=2.0 if key == "loss" else 1.0)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss (weighted)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_write(path, "wb") as handle:
        fig.savefig(handle, format="png")
    plt.close(fig)


def save_image_grid(context, targets, renders, path: Path, gap: int = 2) -> None:
    """Three rows -- context views | ground-truth targets | renders, each (N, 3, H, W) in [0, 1] --
    as one PNG."""
    rows = [to_uint8(images).transpose(0, 2, 3, 1) for images in (context, targets, renders)]  # (N, H, W, 3)
    height, width = rows[0].shape[1:3]
    columns = max(len(r) for r in rows)
    canvas = np.full((3 * height + 2 * gap, columns * width + (columns - 1) * gap, 3), 255, np.uint8)
    for r, images in enumerate(rows):
        for c, image in enumerate(images):
            y, x = r * (height + gap), c * (width + gap)
            canvas[y : y + height, x : x + width] = image
    with atomic_write(path, "wb") as handle:
        Image.fromarray(canvas).save(handle, format="PNG")
