"""Read a splat object back into arrays: what the user sees, in world space.

Deleted vertices are simply absent from the mesh. The object's matrix is applied:
positions as points; for a rotation with uniform scale the Gaussians' quaternions
and scales are composed exactly; any other matrix (non-uniform scale, shear,
mirror) transforms each covariance A Sigma A^T and re-decomposes it into scales and
a rotation. Higher SH bands are copied unchanged (not rotated with the object).
"""

from __future__ import annotations

import bpy
import numpy as np

from . import names
from .build import InputError


def is_splat_object(obj) -> bool:
    return obj is not None and obj.type == "MESH" and bool(obj.get(names.MARKER_PROPERTY))


def splat_object_to_arrays(obj: bpy.types.Object) -> dict:
    """dict(means (N,3), scales (N,3), rotations (N,4) wxyz, opacities (N,), sh (N,K,3)), float32, world space."""
    if not is_splat_object(obj):
        label = getattr(obj, "name", obj)
        raise InputError(f"object {label!r} is not a YoNoSplat Gaussian object; select one made by "
                         f"YoNoSplat (reconstruct or import a Gaussian PLY)")
    if obj.mode != "EDIT":
        return _mesh_to_arrays(obj.data, np.array(obj.matrix_world, dtype=np.float64))
    # In edit mode the edits (deletions) live in the edit mesh, and the mesh's attribute
    # API shows that edit mesh: flush it, then read a plain copy.
    obj.update_from_editmode()
    snapshot = obj.data.copy()
    try:
        return _mesh_to_arrays(snapshot, np.array(obj.matrix_world, dtype=np.float64))
    finally:
        bpy.data.meshes.remove(snapshot)


def _mesh_to_arrays(mesh, matrix: np.ndarray) -> dict:
    count = len(mesh.vertices)
    local = {
        "means": _read(mesh, "position", "vector", count, 3),
        "scales": _read(mesh, names.SCALE, "vector", count, 3),
        "rotations": _read(mesh, names.ROTATION, "value", count, 4),
        "opacities": _read(mesh, names.OPACITY, "value", count, 1).reshape(count),
    }
    bands = [_read(mesh, names.SH_DC, "vector", count, 3)]
    k = 0
    while names.sh_rest_name(k) in mesh.attributes:
        bands.append(_read(mesh, names.sh_rest_name(k), "vector", count, 3))
        k += 1
    local["sh"] = np.stack(bands, axis=1)
    return apply_matrix(local, matrix)


def apply_matrix(arrays: dict, matrix: np.ndarray) -> dict:
    """Gaussians moved by a 4x4 affine matrix (numpy; the object's matrix_world)."""
    if np.array_equal(matrix, np.eye(4)):
        return {key: np.ascontiguousarray(value, dtype=np.float32) for key, value in arrays.items()}
    linear = matrix[:3, :3]
    means = arrays["means"].astype(np.float64) @ linear.T + matrix[:3, 3]
    similarity = _similarity_factor(linear)
    if similarity is not None:
        turn = quat_left_matrix(matrix_to_quat(linear / similarity))
        rotations = arrays["rotations"].astype(np.float64) @ turn.T  # turn * q for every q, one BLAS call
        scales = arrays["scales"].astype(np.float64) * similarity
    else:
        scales, rotations = _transform_covariances(arrays["scales"], arrays["rotations"], linear)
    out = dict(arrays)
    out.update(means=means, scales=scales, rotations=rotations)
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
    r = _quat_to_matrix_entries(rotations.astype(np.float64))
    s = [scales[:, j].astype(np.float64) for j in range(3)]
    # M = A R S: entry (i, j) = s_j * sum_k A_ik R_kj
    m = [[s[j] * (linear[i, 0] * r[0][j] + linear[i, 1] * r[1][j] + linear[i, 2] * r[2][j]) for j in range(3)]
         for i in range(3)]
    entries = tuple(m[i][0] * m[k][0] + m[i][1] * m[k][1] + m[i][2] * m[k][2] for i, k in _UPPER)
    eigenvalues, eigenvectors = symmetric_eigen_3x3(entries)
    return np.sqrt(np.clip(eigenvalues, 0, None)), matrix_to_quat(eigenvectors)


_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def symmetric_eigen_3x3(entries) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (N,3), ascending, and right-handed eigenvector columns (N,3,3) of
    symmetric 3x3 matrices given by their upper entries (a00, a01, a02, a11, a12, a22),
    each (N,), or as an (N,3,3) array.

    Closed form (the trigonometric solution of the characteristic cubic; eigenvectors
    from cross products of rows of A - lambda I), one flat array per entry: numpy's
    batched eigh takes over 10 s for a million 3x3 matrices on two cores.
    Nearly repeated eigenvalues, where the cross products lose accuracy, go to eigh.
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


# Quaternions (wxyz) in numpy: the add-on must not need torch. -------------------------

def _quat_to_matrix_entries(q: np.ndarray):
    """Rotation matrix entries [row][column], each (N,), of wxyz quaternions (normalised here)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = (np.ascontiguousarray(q[:, i]) for i in range(4))
    return [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Rotation matrices (...,3,3) -> unit quaternions (...,4) wxyz with w >= 0.

    Uses the largest of the four candidate denominators, so it stays accurate near 180 degrees.
    """
    m = np.asarray(m, dtype=np.float64)
    shape = m.shape[:-2]
    e = m.reshape(-1, 9)
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = (np.ascontiguousarray(e[:, i]) for i in range(9))
    candidates = (1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22)
    best = np.argmax(np.stack(candidates, -1), axis=-1)
    s = np.sqrt(np.clip(np.choose(best, candidates), 1e-12, None)) * 2
    quarter = s / 4
    options = (  # (w, x, y, z) for each choice of the largest component
        (quarter, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s),
        ((m21 - m12) / s, quarter, (m01 + m10) / s, (m02 + m20) / s),
        ((m02 - m20) / s, (m01 + m10) / s, quarter, (m12 + m21) / s),
        ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, quarter),
    )
    q = np.stack([np.choose(best, [option[c] for option in options]) for c in range(4)], -1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(*shape, 4)


def quat_left_matrix(q: np.ndarray) -> np.ndarray:
    """The 4x4 matrix L with L @ p = q * p (Hamilton product, wxyz) for any quaternion p."""
    w, x, y, z = q
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def _read(mesh, name: str, field: str, count: int, width: int) -> np.ndarray:
    if count == 0:  # every point deleted: Blender drops even the position attribute
        return np.zeros((0, width), dtype=np.float32)
    attribute = mesh.attributes.get(name)
    if attribute is None:
        raise InputError(f"mesh {mesh.name!r} has no {name!r} attribute; it is not a complete YoNoSplat "
                         f"Gaussian object (rebuild it by importing its PLY again)")
    values = np.empty(count * width, dtype=np.float32)
    attribute.data.foreach_get(field, values)
    return values.reshape(count, width)
