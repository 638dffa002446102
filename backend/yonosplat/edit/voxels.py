"""Floaters and connected clusters, found on a sparse voxel grid (numpy only).

The grid is made of cubes of side ``voxel_size`` spanning the splats' centres; only the
voxels that hold a splat's centre are stored, and only they can be solid. A voxel's opacity
is 1 - prod(1 - a) over what the splats put in it: each splat fills the voxel that holds its
centre with its full opacity (so splats smaller than a voxel count), and reaches the centres
of the stored voxels in its 3-sigma box, at most REACH voxels either side of its own, with
its falloff o exp(-q/2). A voxel whose opacity reaches ``opacity_cutoff`` is solid.

- floaters: splats whose own voxel is not solid and that add at least
  ``min_contribution`` to no solid voxel (splat-transform's rule, with this grid);
- cluster: the solid voxels that touch across a face form clusters; the splats of one
  (the one holding a seed point, or else the one with the most splat centres) are kept.

Splats are taken in blocks so that the (splat, voxel) pairs of one block stay small, and the
pairs are made again when they are needed a second time: a filter on a million splats works in
a fraction of the memory of the splats themselves.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..core import GaussianScene
from ..core.geometry import quat_to_matrix
from ..errors import Cancelled, InputError
from .filters import _vector

SIGMAS = 3.0  # a splat's box: where its falloff is below exp(-4.5) = 1 % of its opacity
REACH = 2  # voxels either side of a splat's own that it may reach (bounds the work of huge splats)
PAIRS_PER_BLOCK = 1 << 18  # bounds the memory of one block of (splat, voxel) pairs
SPLATS_PER_BLOCK = 1 << 16
MAX_CELLS_PER_AXIS = 1 << 20  # voxel keys are int64: x + y * nx + z * nx * ny


def floaters_mask(scene: GaussianScene, voxel_size: float = 0.05, opacity_cutoff: float = 0.1,
                  min_contribution: float = 1 / 255, stop: Callable[[], bool] | None = None) -> np.ndarray:
    """Keep splats that belong to solid matter: their own voxel is solid, or they add at
    least ``min_contribution`` to a solid voxel. ``stop``: asked between blocks of work; once
    it returns True, `Cancelled` is raised (a background thread's cancel button)."""
    grid = _Grid.around(scene, voxel_size, "floaters", opacity_cutoff, min_contribution)
    occupancy = grid.occupancy(scene, min_contribution, stop)
    return occupancy.splats_touching(occupancy.opacity >= opacity_cutoff)


def cluster_mask(scene: GaussianScene, voxel_size: float = 1.0, seed=None, opacity_cutoff: float = 0.999,
                 min_contribution: float = 0.1, stop: Callable[[], bool] | None = None) -> np.ndarray:
    """Keep the splats of one connected cluster of solid voxels: the one holding ``seed``
    (the nearest solid voxel to it), or, without a seed, the one with the most splat centres.
    ``stop`` as for `floaters_mask`."""
    if seed is not None:
        seed = _vector(seed, "cluster filter's seed point")  # a NaN seed would pick a cluster at random
    grid = _Grid.around(scene, voxel_size, "cluster", opacity_cutoff, min_contribution)
    occupancy = grid.occupancy(scene, min_contribution, stop)
    solid = np.flatnonzero(occupancy.opacity >= opacity_cutoff)  # indices into occupancy.keys
    if solid.size == 0:
        return np.zeros(scene.num_gaussians, dtype=bool)
    labels = grid.face_connected_labels(occupancy.keys[solid])
    if seed is not None:
        centres = grid.centres(occupancy.keys[solid])
        chosen = labels[np.argmin(((centres - seed) ** 2).sum(axis=1))]
    else:
        label_of_voxel = np.full(len(occupancy.keys), -1)
        label_of_voxel[solid] = labels
        own_labels = label_of_voxel[occupancy.own]
        chosen = np.bincount(own_labels[own_labels >= 0], minlength=solid.size).argmax()
    in_cluster = np.zeros(len(occupancy.keys), dtype=bool)
    in_cluster[solid[labels == chosen]] = True
    return occupancy.splats_touching(in_cluster)


@dataclass
class _Occupancy:
    keys: np.ndarray  # sorted keys of the voxels that hold a splat centre
    opacity: np.ndarray  # the opacity of each of those voxels
    own: np.ndarray  # (N,) each splat's own voxel, an index into keys
    boxes: "_VoxelBoxes"  # replays the (splat, voxel, alpha) contributions

    def splats_touching(self, voxels: np.ndarray) -> np.ndarray:
        """Splats whose own voxel is one of ``voxels`` (a mask over keys), or that add at least
        the grid's smallest contribution to one.

        The contributions are computed again rather than kept from the first pass: a scene
        of large splats has up to (2 REACH + 1)^3 of them per splat, too many to hold.
        """
        keep = voxels[self.own]
        for splat, voxel, alpha in self.boxes.contributions(self.keys, self.own, among=~keep):
            reaches = voxels[voxel] & (alpha >= self.boxes.min_contribution)
            keep[splat[reaches]] = True
        return keep


def _contains(sorted_keys: np.ndarray, keys: np.ndarray) -> np.ndarray:
    if sorted_keys.size == 0:
        return np.zeros(len(keys), dtype=bool)
    index = np.minimum(np.searchsorted(sorted_keys, keys), sorted_keys.size - 1)
    return sorted_keys[index] == keys


@dataclass
class _Grid:
    origin: np.ndarray  # (3,) the corner of voxel (0, 0, 0)
    size: float
    cells: np.ndarray  # (3,) voxels along each axis

    @classmethod
    def around(cls, scene: GaussianScene, size: float, what: str, cutoff: float, contribution: float) -> "_Grid":
        if not (np.isfinite(size) and size > 0):
            raise InputError(f"{what} filter: the voxel size must be a positive number, got {size:g}")
        if not 0 < cutoff <= 1:
            raise InputError(f"{what} filter: the opacity of a solid voxel must lie in (0, 1], got {cutoff:g}")
        if not 0 <= contribution <= 1:
            raise InputError(f"{what} filter: the smallest contribution must lie in [0, 1], got {contribution:g}")
        means = np.asarray(scene.means, dtype=np.float64)
        rotations = np.asarray(scene.rotations)
        shapes_finite = (np.isfinite(np.asarray(scene.scales)).all() and np.isfinite(rotations).all()
                         and np.isfinite(np.asarray(scene.opacities)).all() and (rotations != 0).any(axis=-1).all())
        if not (np.isfinite(means).all() and shapes_finite):
            raise InputError(f"{what} filter: some splats have NaN or infinite values or a zero rotation; run the NaN "
                             f"filter first")
        low = means.min(axis=0) if len(means) else np.zeros(3)
        cells = np.floor((means.max(axis=0) - low) / size).astype(np.int64) + 1 if len(means) else np.ones(3, np.int64)
        if cells.max() > MAX_CELLS_PER_AXIS:
            raise InputError(f"{what} filter: a voxel size of {size:g} cuts the scene into {int(cells.max()):,} voxels "
                             f"along one axis (at most {MAX_CELLS_PER_AXIS:,}); choose a larger voxel size")
        return cls(low, float(size), cells)

    def key(self, cells: np.ndarray) -> np.ndarray:
        cells = np.asarray(cells, dtype=np.int64)  # numpy 1.x would keep int32 cells' products in int32
        return cells[..., 0] + self.cells[0] * (cells[..., 1] + self.cells[1] * cells[..., 2])

    def cell_of_key(self, keys: np.ndarray) -> np.ndarray:
        x = keys % self.cells[0]
        y = (keys // self.cells[0]) % self.cells[1]
        return np.stack([x, y, keys // (self.cells[0] * self.cells[1])], axis=-1)

    def centres(self, keys: np.ndarray) -> np.ndarray:
        return self.origin + (self.cell_of_key(keys) + 0.5) * self.size

    def occupancy(self, scene: GaussianScene, min_contribution: float, stop=None) -> _Occupancy:
        boxes, own_cells = _VoxelBoxes.of(scene, self, min_contribution, stop)
        keys, own = np.unique(self.key(own_cells), return_inverse=True)
        own = own.astype(np.int32).reshape(-1)
        del own_cells
        # opacity 1 - prod(1 - a) accumulates as a sum of -log(1 - a); every splat fills its own voxel
        sums = np.bincount(own, _absorption(boxes.opacities), len(keys))
        for _, voxel, alpha in boxes.contributions(keys, own):
            sums += np.bincount(voxel, _absorption(alpha), len(keys))
        return _Occupancy(keys, -np.expm1(-sums), own, boxes)

    def face_connected_labels(self, solid: np.ndarray) -> np.ndarray:
        """For sorted voxel keys, the smallest index in each one's face-connected component."""
        cells = self.cell_of_key(solid)
        first, second = [], []
        for axis in range(3):
            neighbour = cells.copy()
            neighbour[:, axis] += 1
            inside = neighbour[:, axis] < self.cells[axis]
            found = np.flatnonzero(inside)[_contains(solid, self.key(neighbour[inside]))]
            first.append(found)
            second.append(np.searchsorted(solid, self.key(neighbour[found])))
        first, second = np.concatenate(first), np.concatenate(second)
        labels = np.arange(len(solid))
        while True:  # min-label propagation with pointer jumping: a few dozen rounds at most on real scenes
            lowest = np.minimum(labels[first], labels[second])
            updated = labels.copy()
            np.minimum.at(updated, first, lowest)
            np.minimum.at(updated, second, lowest)
            updated = updated[updated]
            if np.array_equal(updated, labels):
                return labels
            labels = updated


def _absorption(alpha: np.ndarray) -> np.ndarray:
    return -np.log1p(-np.minimum(alpha.astype(np.float64), 1 - 1e-7))


@dataclass
class _VoxelBoxes:
    """Each splat's box of voxels (its 3-sigma box, at most REACH voxels either side of its own),
    and the opacity it puts at the centres of the stored voxels in it.

    Held per splat: only the box's first voxel, its size and the clipped opacity (19 bytes);
    the 3x3 matrices and the (splat, voxel) pairs are made block by block.
    """

    grid: "_Grid"
    scene: GaussianScene
    min_contribution: float
    opacities: np.ndarray  # (N,) float32 in [0, 1]
    low: np.ndarray  # (N, 3) int32, the box's first voxel
    span: np.ndarray  # (N, 3) int8, voxels along each axis (1 to 2 REACH + 1)
    stop: Callable[[], bool] | None = None  # asked before each block: True raises Cancelled

    @classmethod
    def of(cls, scene: GaussianScene, grid: "_Grid", min_contribution: float,
           stop: Callable[[], bool] | None = None) -> tuple["_VoxelBoxes", np.ndarray]:
        """The boxes, and (N, 3) int32 each splat's own voxel."""
        count = scene.num_gaussians
        opacities = np.clip(np.asarray(scene.opacities, dtype=np.float32).reshape(-1), 0.0, 1.0)
        own_cells, low = np.empty((count, 3), np.int32), np.empty((count, 3), np.int32)
        span = np.empty((count, 3), np.int8)
        for first in range(0, count, SPLATS_PER_BLOCK):  # blocks: the rotation matrices stay small
            rows = slice(first, first + SPLATS_PER_BLOCK)
            means = np.asarray(scene.means[rows], dtype=np.float64)
            axes, scales = _axes_and_scales(scene, rows)
            extent = SIGMAS * np.sqrt(((axes * scales[:, None, :]) ** 2).sum(axis=2))  # the 3-sigma box's half-size
            own = np.clip(np.floor((means - grid.origin) / grid.size), 0, grid.cells - 1).astype(np.int64)
            box_low = np.maximum(np.floor((means - extent - grid.origin) / grid.size), own - REACH)
            box_high = np.minimum(np.floor((means + extent - grid.origin) / grid.size), own + REACH)
            box_low, box_high = np.clip(box_low, 0, grid.cells - 1), np.clip(box_high, 0, grid.cells - 1)
            own_cells[rows], low[rows], span[rows] = own, box_low, box_high - box_low + 1
        return cls(grid, scene, float(min_contribution), opacities, low, span, stop), own_cells

    def contributions(self, keys: np.ndarray, own: np.ndarray, among: np.ndarray | None = None):
        """Blocks of (splat, voxel, alpha): what each splat (of the mask ``among``, or all) puts at
        the centre of each stored voxel of its box other than its own (``keys`` sorted, ``own``
        each splat's index into them).

        Splats are grouped by the shape of their box, so a block is one small table of offsets
        added to each splat's corner: no per-pair division.
        """
        grid, span = self.grid, self.span.astype(np.int32)
        shape = span[:, 0] + (2 * REACH + 2) * (span[:, 1] + (2 * REACH + 2) * span[:, 2])
        order = np.argsort(shape, kind="stable")
        if among is not None:
            order = order[among[order]]
        bounds = np.flatnonzero(np.diff(shape[order])) + 1
        for members in np.split(order, bounds) if len(order) else []:
            sx, sy, sz = span[members[0]]
            offsets = np.stack(np.meshgrid(np.arange(sx), np.arange(sy), np.arange(sz), indexing="ij"),
                               -1).reshape(-1, 3).astype(np.int32)
            step = max(1, PAIRS_PER_BLOCK // len(offsets))
            for first in range(0, len(members), step):
                if self.stop is not None and self.stop():
                    raise Cancelled("the voxel filter was cancelled; nothing was changed")
                chosen = np.sort(members[first:first + step])
                cells = (self.low[chosen][:, None, :] + offsets[None]).reshape(-1, 3)
                cell_keys = grid.key(cells)
                voxel = np.minimum(np.searchsorted(keys, cell_keys), len(keys) - 1).astype(np.int32)
                pair = np.repeat(np.arange(len(chosen)), len(offsets))
                stored = (keys[voxel] == cell_keys) & (voxel != own[chosen][pair])  # own voxels: counted apart
                pair, voxel, cells = pair[stored], voxel[stored], cells[stored]
                axes, scales = _axes_and_scales(self.scene, chosen)
                to_local = (axes / scales[:, None, :]).astype(np.float32)  # (R^T d)_j / s_j, one 3x3 a splat
                means = np.asarray(self.scene.means[chosen], dtype=np.float64)
                delta = (grid.origin + (cells + 0.5) * grid.size - means[pair]).astype(np.float32)
                local = np.einsum("pa,paj->pj", delta, to_local[pair])
                alpha = self.opacities[chosen][pair] * np.exp(-0.5 * (local * local).sum(axis=1, dtype=np.float64))
                yield chosen[pair], voxel, alpha


def _axes_and_scales(scene: GaussianScene, rows) -> tuple[np.ndarray, np.ndarray]:
    """The splats' rotation matrices (columns: their axes) and standard deviations, in float64."""
    axes = quat_to_matrix(np.asarray(scene.rotations[rows], dtype=np.float64))
    return axes, np.maximum(np.asarray(scene.scales[rows], dtype=np.float64), 1e-12)
