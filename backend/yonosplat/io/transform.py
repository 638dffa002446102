"""Gaussians moved by a 4x4 affine matrix, in numpy (Blender's export uses it without torch).

Positions move as points. For a similarity (rotation and uniform scale) quaternions
and scales are composed exactly; any other matrix (non-uniform scale, shear, mirror)
transforms each covariance A Sigma A^T and re-decomposes it into scales and a rotation.
The SH bands of degree 1 to 3 turn with the orthogonal part of the matrix, so the
view-dependent colour follows the Gaussians.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from .rotations import matrix_to_quat, orthogonal_part, quat_left_matrix, quat_to_matrix, rotate_sh

def transform_gaussians(arrays: dict, matrix: np.ndarray) -> dict:
    """dict(means, scales, rotations wxyz, opacities, sh) moved by ``matrix``; float32 arrays.

    Other keys are passed through unchanged.
    """
    matrix = np.asarray(matrix, dtype=np.float64)
    if np.array_equal(matrix, np.eye(4)):
        return {key: np.ascontiguousarray(value, dtype=np.float32) for key, value in arrays.items()}
    linear = matrix[:3, :3]
    if not np.isfinite(matrix).all() or abs(np.linalg.det(linear)) < 1e-12:
        raise InputError("the transform is not invertible (a zero scale or NaN in the matrix); fix the object's "
                         "scale before exporting")
    out = dict(arrays)
    out["means"] = np.asarray(arrays["means"], dtype=np.float64) @ linear.T + matrix[:3, 3]
    similarity = _similarity_factor(linear)
    if similarity is not None:
        turn = quat_left_matrix(matrix_to_quat(linear / similarity))
        out["rotations"] = np.asarray(arrays["rotations"], dtype=np.float64) @ turn.T  # turn * q, one BLAS call
        out["scales"] = np.asarray(arrays["scales"], dtype=np.float64) * similarity
        out["sh"] = rotate_sh(arrays["sh"], linear / similarity)
    else:
        out["scales"], out["rotations"] = _transform_covariances(arrays["scales"], arrays["rotations"], linear)
        out["sh"] = rotate_sh(arrays["sh"], orthogonal_part(linear))
    return {key: np.ascontiguousarray(value, dtype=np.float32) for key, value in out.items()}


def _similarity_factor(linear: np.ndarray) -> float | None:
    """c when linear = c * R with R a proper rotation (c > 0), else None."""
    gram = linear.T @ linear
    c_squared = np.trace(gram) / 3.0
    if c_squared <= 0 or np.linalg.det(linear) <= 0:
        return None
    if not np.allclose(gram, c_squared * np.eye(3), rtol=0, atol=1e-6 * c_squared):
        return None
    return float(np.sqrt(c_squared))


def _transform_covariances(scales, rotations, linear):
    """Scales and rotations of the covariances A R S^2 R^T A^T (A = linear).

    On one flat array per matrix entry: numpy is slow on millions of tiny 3x3 matrices.
    """
    r = quat_to_matrix(rotations)
    s = [np.asarray(scales, dtype=np.float64)[:, j] for j in range(3)]
    # M = A R S: entry (i, j) = s_j * sum_k A_ik R_kj
    m = [[s[j] * (linear[i, 0] * r[:, 0, j] + linear[i, 1] * r[:, 1, j] + linear[i, 2] * r[:, 2, j])
          for j in range(3)] for i in range(3)]
    entries = tuple(m[i][0] * m[k][0] + m[i][1] * m[k][1] + m[i][2] * m[k][2] for i, k in _UPPER)
    eigenvalues, eigenvectors = symmetric_eigen_3x3(entries)
    return np.sqrt(np.clip(eigenvalues, 0, None)), matrix_to_quat(eigenvectors)


_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def symmetric_eigen_3x3(entries) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (N,3), ascending, and right-handed eigenvector columns (N,3,3) of
    symmetric 3x3 matrices given by their upper entries (a00, a01, a02, a11, a12, a22),
    each (N,), or as an (N,3,3) array.

    Closed form (the trigonometric solution of the characteristic cubic; eigenvectors
    from cross products of rows of A - lambda I), one flat array per entry, because
    numpy's batched eigh is slow on millions of 3x3 matrices. Nearly repeated
    eigenvalues, where the cross products lose accuracy, go to eigh.
    """
    if isinstance(entries, np.ndarray):
        entries = tuple(entries[:, i, j].astype(np.float64) for i, j in _UPPER)
    a00, a01, a02, a11, a12, a22 = entries
    q = (a00 + a11 + a22) / 3.0
    off = a01 * a01 + a02 * a02 + a12 * a12
    p = np.sqrt(((a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2 * off) / 6.0)
    inv_p = 1.0 / np.where(p > 0, p, 1.0)
    b00, b11, b22 = (a00 - q) * inv_p, (a11 - q) * inv_p, (a22 - q) * inv_p
    b01, b02, b12 = a01 * inv_p, a02 * inv_p, a12 * inv_p
    half_det = (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)) / 2
    phi = np.arccos(np.clip(half_det, -1.0, 1.0)) / 3.0
    largest = q + 2 * p * np.cos(phi)
    smallest = q + 2 * p * np.cos(phi + 2 * np.pi / 3)
    middle = 3 * q - largest - smallest
    v_largest = _null_vector(entries, largest)
    v_smallest = _null_vector(entries, smallest)
    v_middle = np.cross(v_largest, v_smallest)  # so that (smallest, middle, largest) is right-handed
    values = np.stack([smallest, middle, largest], -1)
    vectors = np.stack([v_smallest, v_middle, v_largest], -1)

    gap = np.minimum(largest - middle, middle - smallest)
    close = ~(gap >= 1e-4 * np.abs(largest)) | ~np.isfinite(vectors).all((1, 2))
    if close.any():
        rows = [a00, a01, a02, a01, a11, a12, a02, a12, a22]
        matrices = np.stack([entry[close] for entry in rows], -1).reshape(-1, 3, 3)
        close_values, close_vectors = np.linalg.eigh(matrices)
        flip = np.linalg.det(close_vectors) < 0  # a reflection: flipping one axis keeps the covariance
        close_vectors[flip, :, 0] *= -1
        values[close], vectors[close] = close_values, close_vectors
    return values, vectors


def _null_vector(entries, eigenvalue: np.ndarray) -> np.ndarray:
    """Unit v with (A - lambda I) v = 0: the longest cross product of two rows of A - lambda I."""
    a00, a01, a02, a11, a12, a22 = entries
    d0, d1, d2 = a00 - eigenvalue, a11 - eigenvalue, a22 - eigenvalue
    # rows: (d0, a01, a02), (a01, d1, a12), (a02, a12, d2)
    c01 = (a01 * a12 - a02 * d1, a02 * a01 - d0 * a12, d0 * d1 - a01 * a01)
    c02 = (a01 * d2 - a02 * a12, a02 * a02 - d0 * d2, d0 * a12 - a01 * a02)
    c12 = (d1 * d2 - a12 * a12, a12 * a02 - a01 * d2, a01 * a12 - d1 * a02)
    n01, n02, n12 = (sum(c * c for c in cross) for cross in (c01, c02, c12))
    use01 = (n01 >= n02) & (n01 >= n12)
    use02 = ~use01 & (n02 >= n12)
    picked = [np.where(use01, x, np.where(use02, y, z)) for x, y, z in zip(c01, c02, c12)]
    length = np.sqrt(np.where(use01, n01, np.where(use02, n02, n12)))
    return np.stack(picked, -1) / length[:, None]
