"""A clean-up filter with its parameters (a `Step`), and running several in order.

The command line builds steps from its options, the add-on from an operator's settings;
both call `apply_steps` (or `Step.keep` for a preview), so a filter means the same in each.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..core import GaussianScene
from ..errors import InputError
from . import filters, voxels

# kind -> the mask function and the name a user reads in reports
_MASKS = {
    "nan": (filters.finite_mask, "NaN filter"),
    "value": (filters.value_mask, "value filter"),
    "box": (filters.in_box_mask, "box filter"),
    "sphere": (filters.in_sphere_mask, "sphere filter"),
    "size": (filters.size_mask, "size filter"),
    "floaters": (voxels.floaters_mask, "floater filter"),
    "cluster": (voxels.cluster_mask, "cluster filter"),
    "decimate": (filters.decimate_mask, "decimation"),
}
KINDS = tuple(_MASKS) + ("harmonics",)


@dataclass(frozen=True)
class Step:
    """One filter: ``kind`` (see KINDS) and the keyword arguments of its function in filters/voxels."""

    kind: str
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise InputError(f"unknown clean-up filter {self.kind!r}; use one of {', '.join(KINDS)}")

    @property
    def label(self) -> str:
        return "SH reduction" if self.kind == "harmonics" else _MASKS[self.kind][1]

    def keep(self, scene: GaussianScene) -> np.ndarray | None:
        """The mask of splats this step keeps (None for the SH reduction, which removes no splat)."""
        if self.kind == "harmonics":
            filters.reduce_sh_degree(scene, **self.params)  # checks the degree
            return None
        return _MASKS[self.kind][0](scene, **self.params)

    def run(self, scene: GaussianScene) -> tuple[GaussianScene, int]:
        """(the scene after this step, how many splats it removed); raises if it would remove all."""
        if self.kind == "harmonics":
            return filters.reduce_sh_degree(scene, **self.params), 0
        keep = kept_or_fail(self.keep(scene), self.label)
        removed = int(len(keep) - np.count_nonzero(keep))
        return (scene[keep] if removed else scene), removed


def kept_or_fail(keep: np.ndarray, what: str) -> np.ndarray:
    """``keep`` itself, or an InputError when it keeps no splat (a filter must leave something)."""
    if len(keep) and not keep.any():
        raise InputError(f"the {what} would remove all {len(keep):,} splats; nothing was changed: loosen its "
                         f"parameters")
    return keep


def apply_steps(scene: GaussianScene, steps: list[Step]) -> tuple[GaussianScene, list[tuple[Step, int]]]:
    """Run ``steps`` in order: (the final scene, [(step, splats it removed)])."""
    done = []
    for step in steps:
        scene, removed = step.run(scene)
        done.append((step, removed))
    return scene, done
