"""`GaussianScene`: the one container of Gaussians, from the network to every file format.

Fields are numpy arrays or torch tensors (the network's output and the optimisers keep
tensors; files and Blender keep numpy), with any leading batch dimensions before the
Gaussian axis: means (..., N, 3). Covariances are derived, never stored, so scales and
rotations cannot disagree with them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import InputError
from .arrays import as_float64, is_tensor, namespace, to_numpy, to_tensor
from .geometry import (build_covariance, matrix_to_quat, orthogonal_part, quat_left_matrix, similarity_factor,
                       transform_covariances)
from .sh import rotate_sh, sh_degree_of, sh_to_rgb


@dataclass
class GaussianScene:
    """Gaussians in one world frame (OpenCV axes unless the producer says otherwise)."""

    means: Any  # (..., N, 3)
    scales: Any  # (..., N, 3) standard deviations
    rotations: Any  # (..., N, 4) unit wxyz quaternions, world frame
    opacities: Any  # (..., N) in [0, 1]
    sh: Any  # (..., N, K, 3) SH coefficients, K = (sh_degree + 1) ** 2
    extra: dict[str, Any] = field(default_factory=dict)  # other per-Gaussian values by name (PLY properties)

    # Fields indexed per Gaussian by `__getitem__`; subclasses add theirs.
    PER_GAUSSIAN = ("means", "scales", "rotations", "opacities", "sh")

    @property
    def num_gaussians(self) -> int:
        return int(self.means.shape[-2])

    @property
    def sh_degree(self) -> int:
        return sh_degree_of(self.sh.shape[-2])

    @property
    def colors(self):
        """(..., N, 3) base colour in [0, 1] (the view-independent SH band)."""
        return namespace(self.sh).clip(sh_to_rgb(self.sh[..., 0, :]), 0.0, 1.0)

    @property
    def covariances(self):
        """(..., N, 3, 3) world covariances R diag(s^2) R^T, in the dtype of the scales."""
        return build_covariance(self.scales, self.rotations)

    def __getitem__(self, key) -> "GaussianScene":
        """Index the leading axis of every per-Gaussian field: a mask or indices select
        Gaussians of an (N, ...) scene, an integer picks one scene of a batch."""
        changes = {name: getattr(self, name)[key] for name in self.PER_GAUSSIAN}
        changes["extra"] = {name: values[key] for name, values in self.extra.items()}
        return dataclasses.replace(self, **changes)

    def to_torch(self, device=None, dtype=None) -> "GaussianScene":
        """The same scene as float32 (or ``dtype``) tensors on ``device``."""
        return dataclasses.replace(self, **{name: to_tensor(getattr(self, name), device, dtype)
                                            for name in GaussianScene.PER_GAUSSIAN})

    def to_numpy(self) -> "GaussianScene":
        """The same scene as float32 numpy arrays (detached)."""
        return dataclasses.replace(self, **{name: to_numpy(getattr(self, name))
                                            for name in GaussianScene.PER_GAUSSIAN})

    def transformed(self, matrix) -> "GaussianScene":
        """The scene moved by a 4x4 affine ``matrix`` (numpy, float32 results), as
        `GaussianTransform` moves each field."""
        if is_tensor(self.means):
            raise TypeError("transformed() works on numpy scenes; call to_numpy() first")
        move = GaussianTransform.of(matrix)
        if move.is_identity:
            return self.to_numpy()
        scales, rotations = move.frames(self.scales, self.rotations)
        return dataclasses.replace(self, means=to_numpy(move.points(self.means)), scales=to_numpy(scales),
                                   rotations=to_numpy(rotations), opacities=to_numpy(self.opacities),
                                   sh=to_numpy(rotate_sh(self.sh, move.sh_rotation)))

    def arrays(self) -> dict[str, Any]:
        """The per-Gaussian fields by name (what the add-on and the worker protocol exchange)."""
        return {name: getattr(self, name) for name in self.PER_GAUSSIAN}


@dataclass(frozen=True)
class GaussianTransform:
    """A 4x4 affine matrix as it moves Gaussians, one field at a time (Blender's Apply Transform
    moves an object's attributes group by group).

    Positions move as points. For a similarity (rotation and uniform scale) rotations and
    scales are composed exactly; any other invertible matrix (non-uniform scale, shear,
    mirror) transforms each covariance A Sigma A^T and re-decomposes it. The SH bands of
    degree 1 to 3 turn with ``sh_rotation``, the orthogonal part of the matrix, so the
    view-dependent colour follows the Gaussians (``rotate_sh``, or ``sh_band_rotations`` band
    by band).
    """

    matrix: np.ndarray  # (4, 4) float64
    similarity: float | None  # c where the linear part is c times a rotation, else None

    @classmethod
    def of(cls, matrix) -> "GaussianTransform":
        matrix = np.asarray(matrix, dtype=np.float64)
        if matrix.shape != (4, 4):
            raise InputError(f"a scene transform must be a 4x4 matrix, got shape {matrix.shape}")
        if not np.isfinite(matrix).all() or abs(np.linalg.det(matrix[:3, :3])) < 1e-12:
            raise InputError("the transform is not invertible (a zero scale or NaN in the matrix); fix the object's "
                             "scale, or pass an invertible matrix")
        return cls(matrix, similarity_factor(matrix[:3, :3]))

    @property
    def is_identity(self) -> bool:
        return bool(np.array_equal(self.matrix, np.eye(4)))

    @property
    def sh_rotation(self) -> np.ndarray:
        linear = self.matrix[:3, :3]
        return linear / self.similarity if self.similarity is not None else orthogonal_part(linear)

    def points(self, means) -> np.ndarray:
        """(N, 3) float64 positions moved."""
        return as_float64(means) @ self.matrix[:3, :3].T + self.matrix[:3, 3]

    def frames(self, scales, rotations) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) scales and (N, 4) wxyz rotations (float64) of the moved Gaussians."""
        if self.similarity is None:
            return transform_covariances(scales, rotations, self.matrix[:3, :3])
        turn = quat_left_matrix(matrix_to_quat(self.sh_rotation))
        return as_float64(scales) * self.similarity, as_float64(rotations) @ turn.T  # turn * q, one product

