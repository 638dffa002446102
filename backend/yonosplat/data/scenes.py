"""The scene representation every dataset reader returns: posed frames of one sequence.

A `SceneRecord` holds cameras for all its frames up front and decodes images on demand,
so that a training sampler can choose views from the cameras alone and then decode only
the few frames it uses.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np


@dataclass
class SceneRecord:
    key: str  # unique scene name within its dataset
    c2w: np.ndarray  # (F, 4, 4) float64 camera-to-world, OpenCV axes, the dataset's units
    intrinsics: np.ndarray  # (F, 3, 3) float64 normalised K (first row / W, second row / H)
    timestamps: np.ndarray  # (F,) int64, increasing along the sequence
    load_image: Callable[[int], np.ndarray] = field(repr=False)  # frame index -> uint8 (H, W, 3) RGB
    source: str = ""  # file or folder the scene came from, for error messages
    # frame index -> float32 (H, W) z-depth in the scene's units, 0 where unknown; None: no depth
    load_depth: Callable[[int], np.ndarray] | None = field(default=None, repr=False)

    @property
    def num_frames(self) -> int:
        return int(self.c2w.shape[0])

    def images(self, indices) -> list[np.ndarray]:
        return [self.load_image(int(i)) for i in indices]

    @property
    def has_depth(self) -> bool:
        return self.load_depth is not None

    def depths(self, indices) -> list[np.ndarray]:
        return [self.load_depth(int(i)) for i in indices]


def normalized_k(fx: float, fy: float, cx: float, cy: float, width: float, height: float) -> np.ndarray:
    return np.array([[fx / width, 0.0, cx / width], [0.0, fy / height, cy / height], [0.0, 0.0, 1.0]])


def pixel_k(k_normalized: np.ndarray, width: int, height: int) -> np.ndarray:
    k = np.array(k_normalized, dtype=np.float64, copy=True)
    k[..., 0, :] *= width
    k[..., 1, :] *= height
    return k
