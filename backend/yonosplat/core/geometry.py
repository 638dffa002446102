"""Rotations, covariances and camera poses: one definition of each, for numpy and torch.

Conventions used throughout the project:
  * cameras are camera-to-world (c2w) 4x4 matrices in OpenCV axes (x right, y down,
    z forward) unless a name says otherwise;
  * quaternions are (w, x, y, z) and need not be normalised on input;
  * intrinsics K are 3x3 in pixels; "normalised" K divides the first row by the
    width and the second by the height.

Every function here takes numpy arrays or torch tensors (see `arrays`), except the
few marked numpy only, which serve the file formats and Blender's export.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from .arrays import as_float, as_float64, constant_like, copy, namespace

# OpenCV camera axes <-> OpenGL / Blender / nerfstudio camera axes (flip y and z).
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def _unit(vectors):
    xp = namespace(vectors)
    return vectors / xp.clip(xp.sqrt((vectors * vectors).sum(-1, keepdims=True)), 1e-12, None)


def quat_to_matrix(quats, dtype=None):
    """(..., 4) wxyz quaternions (any length) -> (..., 3, 3) rotation matrices."""
    xp = namespace(quats)
    w, x, y, z = (_unit(as_float(quats, dtype))[..., i] for i in range(4))
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )
    return xp.stack(rows, -1).reshape(*w.shape, 3, 3)


def matrix_to_quat(rot):
    """(..., 3, 3) rotation matrices -> (..., 4) unit wxyz quaternions with w >= 0.

    Each element uses the best conditioned of the four standard formulas (the one with
    the largest quaternion component), so near-180-degree rotations stay accurate.
    """
    xp = namespace(rot)
    m = as_float(rot)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    s21, s12, s02, s20, s10, s01 = m[..., 2, 1], m[..., 1, 2], m[..., 0, 2], m[..., 2, 0], m[..., 1, 0], m[..., 0, 1]
    # Row i is 4 * q_i * q: exact for any i, best conditioned where |q_i| is largest.
    candidates = (
        xp.stack([1 + m00 + m11 + m22, s21 - s12, s02 - s20, s10 - s01], -1),
        xp.stack([s21 - s12, 1 + m00 - m11 - m22, s10 + s01, s02 + s20], -1),
        xp.stack([s02 - s20, s10 + s01, 1 - m00 + m11 - m22, s21 + s12], -1),
        xp.stack([s10 - s01, s20 + s02, s21 + s12, 1 - m00 - m11 + m22], -1),
    )
    best = xp.argmax(xp.stack([c[..., i] for i, c in enumerate(candidates)], -1), -1)[..., None]
    q = candidates[0]
    for i in (1, 2, 3):
        q = xp.where(best == i, candidates[i], q)
    return canonical_quat(_unit(q))


def canonical_quat(q):
    """Each (..., 4) wxyz quaternion with the sign that makes w >= 0: the same rotation, by
    an angle of at most 180 degrees."""
    return namespace(q).where(q[..., :1] < 0, -q, q)


def quat_multiply(a, b):
    """Hamilton product a * b of (..., 4) wxyz quaternions (the rotation b, then a)."""
    xp = namespace(a)
    aw, ax, ay, az = (a[..., i] for i in range(4))
    bw, bx, by, bz = (b[..., i] for i in range(4))
    return xp.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], -1)


def build_covariance(scales, quats):
    """Sigma = R S S^T R^T from (..., 3) standard deviations and (..., 4) wxyz quaternions."""
    rs = quat_to_matrix(quats, dtype=scales.dtype) * scales[..., None, :]
    return rs @ rs.swapaxes(-1, -2)


def covariance_to_scale_rotation(cov):
    """(..., 3, 3) covariances -> standard deviations (..., 3) and wxyz rotations (..., 4)
    with cov = R diag(s^2) R^T. Eigen-decomposition in float64 (numpy answers in float64,
    tensors in their own dtype); the eigenvector frame is made right-handed so that it
    is a rotation."""
    xp = namespace(cov)
    c = as_float64(cov)
    evals, evecs = xp.linalg.eigh(0.5 * (c + c.swapaxes(-1, -2)))
    sign = xp.where(xp.linalg.det(evecs) < 0, -1.0, 1.0)
    evecs = xp.concatenate([evecs[..., :2], evecs[..., 2:] * sign[..., None, None]], -1)
    scales, quats = xp.sqrt(xp.clip(evals, 0.0, None)), matrix_to_quat(evecs)
    return (scales, quats) if xp is np else (scales.to(cov.dtype), quats.to(cov.dtype))


def invert_rigid(mat):
    """Inverse of (..., 4, 4) rigid transforms."""
    xp = namespace(mat)
    rot_t = mat[..., :3, :3].swapaxes(-1, -2)
    out = xp.zeros_like(mat)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -(rot_t @ mat[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1
    return out


def look_at(eyes: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(..., 4, 4) OpenCV camera-to-world of cameras at ``eyes`` (..., 3) looking at ``target`` (3,),
    the world direction ``up`` pointing up in the picture (numpy only; up must not be parallel
    to the view direction)."""
    eyes = np.asarray(eyes, dtype=np.float64)
    forward = _unit(np.asarray(target, dtype=np.float64) - eyes)
    right = _unit(np.cross(forward, np.broadcast_to(np.asarray(up, dtype=np.float64), forward.shape)))
    c2w = np.zeros((*eyes.shape[:-1], 4, 4))
    c2w[..., :3, 0], c2w[..., :3, 1], c2w[..., :3, 2] = right, np.cross(forward, right), forward
    c2w[..., :3, 3], c2w[..., 3, 3] = eyes, 1.0
    return c2w


def opencv_to_opengl(c2w):
    """Camera-to-world in OpenCV axes -> OpenGL/Blender/nerfstudio axes (and back: it is an involution)."""
    return c2w @ constant_like(OPENCV_TO_OPENGL, c2w)


BLENDER_SENSOR_WIDTH_MM = 36.0  # Blender's default camera sensor width


def pinhole_to_blender_lens(K, width: int, height: int,
                            sensor_width: float = BLENDER_SENSOR_WIDTH_MM) -> tuple[float, float, float]:
    """Pixel K of a W x H image -> Blender's (lens in mm, shift_x, shift_y) for a horizontal
    sensor fit. Blender has square pixels (fy is not used) and measures both shifts in units
    of the fitted side, here the width, whatever the image's orientation."""
    fx, cx, cy = float(K[0][0]), float(K[0][2]), float(K[1][2])
    return fx * sensor_width / width, (width / 2.0 - cx) / width, (cy - height / 2.0) / width


def denormalize_intrinsics(K, width: float, height: float):
    """Normalised K (first row / width, second row / height) -> pixel K."""
    return K * constant_like(np.array([[width], [height], [1.0]]), K)


def max_pairwise_distance(c2w):
    """Largest distance between any two camera centres of (..., V, 4, 4) poses."""
    xp = namespace(c2w)
    centres = c2w[..., :3, 3]
    offsets = centres[..., :, None, :] - centres[..., None, :, :]
    # Clamped: each camera's zero distance to itself would give sqrt a NaN gradient.
    return xp.amax(xp.sqrt(xp.clip((offsets * offsets).sum(-1), 1e-30, None)), (-2, -1))


def normalize_poses(c2w, eps: float = 1e-6):
    """Training/inference pose normalisation of (..., V, 4, 4) c2w poses.

    Translations are divided by the largest pairwise camera distance, then every pose is
    expressed relative to view 0. Returns (normalised poses, scale) with
    ``c2w = c2w[0] @ (normalised with translation * scale)``.
    Raises InputError for coincident cameras (scale below ``eps``).
    """
    scale = max_pairwise_distance(c2w)
    if bool((scale < eps).any()):
        raise InputError(
            "the given camera poses have coincident centres (largest pairwise distance "
            f"{float(scale.min()):.3g}); poses need a baseline, or run pose-free"
        )
    scaled = copy(c2w)
    scaled[..., :3, 3] = scaled[..., :3, 3] / scale[..., None, None]
    relative = invert_rigid(scaled[..., :1, :, :]) @ scaled
    return relative, scale


def rotation_angle(rot_a, rot_b, eps: float = 0.0):
    """Geodesic angle in radians between (..., 3, 3) rotations.

    ``eps`` keeps the cosine inside (-1, 1) where a gradient is wanted: arccos has an
    infinite slope at +-1, and identical rotations are common in training.
    """
    xp = namespace(rot_a)
    rel = rot_a.swapaxes(-1, -2) @ rot_b
    cos = xp.clip((rel[..., 0, 0] + rel[..., 1, 1] + rel[..., 2, 2] - 1) / 2, -1.0 + eps, 1.0 - eps)
    return xp.arccos(cos)


def rotation_angle_deg(rot_a, rot_b):
    """Geodesic angle in degrees between (..., 3, 3) rotations."""
    return namespace(rot_a).rad2deg(rotation_angle(rot_a, rot_b))


def check_rigid(c2w, what: str = "camera pose", tol: float = 1e-3) -> None:
    """Raise InputError unless (4, 4) or (..., 4, 4) matrices are finite rigid transforms.

    ``what`` names the input in the message; for a batch the bad matrix's index follows it.
    """
    xp = namespace(c2w)
    if tuple(c2w.shape[-2:]) != (4, 4):
        raise InputError(f"{what}: expected 4x4 matrices, got shape {tuple(c2w.shape)}")
    if not bool(xp.isfinite(c2w).all()):
        raise InputError(f"{what}: camera matrix contains NaN or infinite values")
    mat = as_float64(c2w)
    rot = mat[..., :3, :3]
    ortho_err = xp.amax(xp.abs(rot @ rot.swapaxes(-1, -2) - constant_like(np.eye(3), rot)), (-1, -2))
    det = xp.linalg.det(rot)
    bottom = xp.amax(xp.abs(mat[..., 3, :] - constant_like(np.array([0, 0, 0, 1.0]), mat)), -1)
    bad = (ortho_err > tol) | (xp.abs(det - 1) > tol) | (bottom > tol)
    if bool(bad.any()):
        idx = int(np.flatnonzero(np.asarray(bad.reshape(-1).tolist()))[0])
        label = what if c2w.ndim == 2 else f"{what} {idx}"
        raise InputError(
            f"{label} is not a rigid transform (rotation orthogonality error "
            f"{float(ortho_err.reshape(-1)[idx]):.3g}, det {float(det.reshape(-1)[idx]):.4f}); "
            "pass camera-to-world matrices with a pure rotation and no scale, shear or mirroring"
        )


# ---------------------------------------------------------------------------------------
# numpy only: the Gaussian transforms of the file formats and Blender's export
# ---------------------------------------------------------------------------------------

def quat_left_matrix(q: np.ndarray) -> np.ndarray:
    """The 4x4 matrix L with L @ p = q * p (Hamilton product, wxyz) for any quaternion p."""
    w, x, y, z = q
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def orthogonal_part(linear: np.ndarray) -> np.ndarray:
    """The orthogonal factor U of the polar decomposition linear = U P (the nearest rotation or mirror)."""
    u, _, vt = np.linalg.svd(np.asarray(linear, dtype=np.float64))
    return u @ vt


def similarity_factor(linear: np.ndarray) -> float | None:
    """c when the 3x3 ``linear`` = c * R with R a proper rotation (c > 0), else None."""
    gram = linear.T @ linear
    c_squared = np.trace(gram) / 3.0
    if c_squared <= 0 or np.linalg.det(linear) <= 0:
        return None
    if not np.allclose(gram, c_squared * np.eye(3), rtol=0, atol=1e-6 * c_squared):
        return None
    return float(np.sqrt(c_squared))


_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def transform_covariances(scales: np.ndarray, rotations: np.ndarray, linear: np.ndarray):
    """Scales and rotations of the covariances A R S^2 R^T A^T (A = linear, any invertible 3x3).

    Computed on one flat array per matrix entry: numpy is slow on millions of tiny 3x3 matrices.
    """
    r = quat_to_matrix(rotations)
    s = [np.asarray(scales, dtype=np.float64)[:, j] for j in range(3)]
    # M = A R S: entry (i, j) = s_j * sum_k A_ik R_kj
    m = [[s[j] * (linear[i, 0] * r[:, 0, j] + linear[i, 1] * r[:, 1, j] + linear[i, 2] * r[:, 2, j])
          for j in range(3)] for i in range(3)]
    entries = tuple(m[i][0] * m[k][0] + m[i][1] * m[k][1] + m[i][2] * m[k][2] for i, k in _UPPER)
    eigenvalues, eigenvectors = symmetric_eigen_3x3(entries)
    return np.sqrt(np.clip(eigenvalues, 0, None)), matrix_to_quat(eigenvectors)


def symmetric_eigen_3x3(entries) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (N,3), ascending, and right-handed eigenvector columns (N,3,3) of
    symmetric 3x3 matrices given by their upper entries (a00, a01, a02, a11, a12, a22),
    each (N,), or as an (N,3,3) array.

    Closed form (the trigonometric solution of the characteristic cubic; eigenvectors
    from cross products of rows of A - lambda I), because numpy's batched eigh is slow
    on millions of 3x3 matrices. Nearly repeated eigenvalues, where the cross products
    lose accuracy, go to eigh.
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
