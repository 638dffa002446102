"""Camera paths: a smooth fly-through of given cameras, a closed loop through them, or an
orbit around a point. numpy only (the Blender add-on imports it).

A path is a list of frames. Input camera i sits at frame i * frames_per_camera and is
reproduced there exactly; between two keys:
  * the position follows a cubic Hermite curve through the camera centres whose tangent
    directions are those of the centripetal Catmull-Rom spline (no cusps or loops where
    cameras bunch up). Each segment takes the same number of frames, so the tangents'
    lengths are chosen to match on both sides of a key: the speed never jumps there,
    it slows down smoothly before a short segment;
  * the rotation follows Shoemake's SQUAD on unit quaternions, each taken with the sign
    nearest its neighbour's, so a camera never spins the long way round;
  * fx, fy, cx, cy (and the skew) follow the same curve as the position, in pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from .geometry import canonical_quat, check_rigid, look_at, matrix_to_quat, quat_multiply, quat_to_matrix

PATH_KINDS = ("cameras", "loop", "orbit")  # open path through the cameras, closed loop, orbit


@dataclass
class CameraPath:
    c2w: np.ndarray  # (F, 4, 4) float64, OpenCV camera-to-world (x right, y down, z forward)
    K: np.ndarray  # (F, 3, 3) float64 pixel intrinsics
    width: int
    height: int
    key_frames: list[int] = field(default_factory=list)  # key_frames[i]: the frame that is input camera i

    def __len__(self) -> int:
        return int(self.c2w.shape[0])


def interpolate_cameras(c2w, K, width: int, height: int, frames_per_camera: int = 24,
                        closed: bool = False) -> CameraPath:
    """A path through N >= 2 cameras in order: c2w (N, 4, 4) OpenCV, K (N, 3, 3) in pixels of a
    ``width`` x ``height`` image (callers rescale K to one size first).

    Open: (N - 1) * frames_per_camera + 1 frames, ending on the last camera. Closed: N *
    frames_per_camera frames, the last of which leads back to camera 0 (not repeated).
    """
    c2w, K = _checked_cameras(c2w, K, width, height, "camera path")
    count = c2w.shape[0]
    if count < 2:
        raise InputError(f"a camera path needs at least 2 cameras, got {count}; give two or more cameras")
    steps = _whole_number(frames_per_camera, "frames_per_camera", 1)
    u = np.arange(steps) / steps
    segments = np.arange(count if closed else count - 1)
    segment_of = np.repeat(segments, steps)
    u_of = np.tile(u, len(segments))
    if not closed:  # the last camera closes an open path
        segment_of, u_of = np.append(segment_of, segments[-1]), np.append(u_of, 1.0)

    positions = _hermite_spline(c2w[:, :3, 3], closed, segment_of, u_of)
    rotations = quat_to_matrix(_squad(matrix_to_quat(c2w[:, :3, :3]), closed, segment_of, u_of))
    lens = _hermite_spline(_lens_vector(K), closed, segment_of, u_of)

    frames = np.tile(np.eye(4), (len(u_of), 1, 1))
    frames[:, :3, :3], frames[:, :3, 3] = rotations, positions
    intrinsics = _lens_matrix(lens)
    keys = [i * steps for i in range(count)]
    # The splines pass through the keys to rounding; the inputs themselves are put there exactly.
    frames[keys], intrinsics[keys] = c2w, K
    return CameraPath(frames, intrinsics, int(width), int(height), keys)


def orbit_path(center, c2w, K, width: int, height: int, frames: int = 120) -> CameraPath:
    """One closed orbit around ``center`` (3,), looking at it, with the first camera's K.

    The orbit lies in the plane perpendicular to the cameras' mean up direction (OpenCV up
    is each camera's -y), at their mean height above ``center`` along it and at their mean
    distance from it; it starts at camera 0's side and turns towards camera 1's.
    """
    c2w, K = _checked_cameras(c2w, K, width, height, "orbit")
    center = np.asarray(center, dtype=np.float64)
    if center.shape != (3,) or not np.isfinite(center).all():
        raise InputError(f"orbit: the centre must be 3 finite numbers, got {center.tolist()!r}")
    count = _whole_number(frames, "orbit frames", 2)

    up = -c2w[:, :3, 1].sum(0)
    if np.linalg.norm(up) < 1e-6 * len(c2w):
        raise InputError("orbit: the cameras' up directions cancel out, so there is no plane to orbit in; "
                         "give cameras that are roughly upright")
    up /= np.linalg.norm(up)
    offsets = c2w[:, :3, 3] - center
    rise = float(np.mean(offsets @ up))
    distance = float(np.mean(np.linalg.norm(offsets, axis=1)))
    radius = float(np.sqrt(max(distance ** 2 - rise ** 2, 0.0)))
    if radius <= 1e-6 * max(distance, 1e-12):
        raise InputError("orbit: the cameras sit on the centre or straight above or below it, so the orbit "
                         "would have no radius; give cameras around the scene or another centre")

    flat = offsets - np.outer(offsets @ up, up)
    start = flat[0] if np.linalg.norm(flat[0]) > 1e-9 * distance else _any_perpendicular(up)
    start = start / np.linalg.norm(start)
    side = np.cross(up, start)
    if len(flat) > 1 and flat[1] @ side < 0:  # turn the way the cameras go
        side = -side
    angles = 2 * np.pi * np.arange(count) / count
    eyes = center + rise * up + radius * (np.cos(angles)[:, None] * start + np.sin(angles)[:, None] * side)
    return CameraPath(look_at(eyes, center, up), np.repeat(K[:1], count, 0), int(width), int(height), [])


def make_path(kind: str, c2w, K, width: int, height: int, frames_per_camera: int = 24,
              orbit_frames: int = 120, center=None) -> CameraPath:
    """The path of one of PATH_KINDS; ``center`` is needed for "orbit" (see splat_center)."""
    if kind == "cameras":
        return interpolate_cameras(c2w, K, width, height, frames_per_camera, closed=False)
    if kind == "loop":
        return interpolate_cameras(c2w, K, width, height, frames_per_camera, closed=True)
    if kind == "orbit":
        if center is None:
            raise InputError("an orbit path needs a centre; give the splats' centre (splat_center)")
        return orbit_path(center, c2w, K, width, height, orbit_frames)
    raise InputError(f"camera path {kind!r}: choose one of {', '.join(PATH_KINDS)}")


def splat_center(means, opacities=None) -> np.ndarray:
    """(3,) centre of a reconstruction: the opacity-weighted median of the splat positions on
    each axis, which a few far floaters do not move (a mean would)."""
    means = np.asarray(means, dtype=np.float64).reshape(-1, 3)
    weights = np.ones(len(means)) if opacities is None else np.asarray(opacities, dtype=np.float64).reshape(-1)
    if len(weights) != len(means):
        raise InputError(f"splat centre: {len(weights)} opacities for {len(means)} splats")
    usable = np.isfinite(means).all(1) & np.isfinite(weights) & (weights > 0)
    if not usable.any():
        raise InputError("splat centre: no splat has a finite position and an opacity above 0; "
                         "the reconstruction is empty")
    means, weights = means[usable], weights[usable]
    center = np.empty(3)
    for axis in range(3):
        order = np.argsort(means[:, axis], kind="stable")
        cumulative = np.cumsum(weights[order])
        center[axis] = means[order[np.searchsorted(cumulative, 0.5 * cumulative[-1])], axis]
    return center


# ---------------------------------------------------------------------------------------
# input checks
# ---------------------------------------------------------------------------------------

def _checked_cameras(c2w, K, width, height, what: str) -> tuple[np.ndarray, np.ndarray]:
    c2w, K = np.asarray(c2w, dtype=np.float64), np.asarray(K, dtype=np.float64)
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4) or K.shape != (len(c2w), 3, 3):
        raise InputError(f"{what}: needs camera-to-world matrices (N, 4, 4) and intrinsics (N, 3, 3), got "
                         f"{c2w.shape} and {K.shape}")
    if len(c2w) == 0:
        raise InputError(f"{what}: no cameras given; give at least one camera")
    for index in range(len(c2w)):
        if not np.isfinite(c2w[index]).all():
            raise InputError(f"{what}: camera {index}'s pose contains NaN or infinite values; "
                             "give finite camera-to-world matrices")
        if not np.isfinite(K[index]).all():
            raise InputError(f"{what}: camera {index}'s intrinsics contain NaN or infinite values; "
                             "give finite focal lengths and principal points in pixels")
        for name, value in (("fx", K[index, 0, 0]), ("fy", K[index, 1, 1])):
            if not value > 0:
                raise InputError(f"{what}: camera {index} has focal length {name}={value:g}; "
                                 "give positive focal lengths in pixels")
    check_rigid(c2w, f"{what}: camera")
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise InputError(f"{what}: image {name} {value!r} must be a whole number of pixels >= 1")
    return c2w, K


def _whole_number(value, name: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise InputError(f"camera path: {name} {value!r} must be a whole number >= {low}")
    return int(value)


# ---------------------------------------------------------------------------------------
# positions and intrinsics: Hermite curves with centripetal Catmull-Rom tangent directions
# ---------------------------------------------------------------------------------------

def _hermite_spline(points: np.ndarray, closed: bool, segment_of: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(N, D) key values -> values at frames (segment index, fraction u in [0, 1])."""
    tangents = _tangents(points, closed)
    count = len(points)
    start, end = segment_of, (segment_of + 1) % count
    u = u[:, None]
    u2, u3 = u * u, u * u * u
    return ((2 * u3 - 3 * u2 + 1) * points[start] + (u3 - 2 * u2 + u) * tangents[start]
            + (-2 * u3 + 3 * u2) * points[end] + (u3 - u2) * tangents[end])


def _tangents(points: np.ndarray, closed: bool) -> np.ndarray:
    """Per key: the velocity per segment (shared by the segments on either side of it)."""
    if closed:
        before, after = np.roll(points, 1, 0), np.roll(points, -1, 0)
    else:  # mirror the second and second-last keys beyond the ends: the ends move along their chord
        before = np.concatenate([2 * points[:1] - points[1:2], points[:-1]])
        after = np.concatenate([points[1:], 2 * points[-1:] - points[-2:-1]])
    # centripetal knot intervals: the square root of the distance between keys
    d_before = np.sqrt(np.linalg.norm(points - before, axis=1))[:, None]
    d_after = np.sqrt(np.linalg.norm(after - points, axis=1))[:, None]
    shorter = np.minimum(d_before, d_after)
    moving = shorter > 0  # a key that coincides with a neighbour is a standstill
    safe_before, safe_after = np.where(moving, d_before, 1.0), np.where(moving, d_after, 1.0)
    # the derivative of the centripetal (Barry-Goldman) spline at the key, per unit of knot parameter
    slope = ((points - before) / safe_before - (after - before) / (safe_before + safe_after)
             + (after - points) / safe_after)
    # Per segment of frames, scaled by the shorter interval: the same tangent serves both sides and is
    # never longer than what the centripetal spline uses on either of them.
    return np.where(moving, shorter * slope, 0.0)


def _lens_vector(K: np.ndarray) -> np.ndarray:
    return np.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 0, 1]], -1)


def _lens_matrix(lens: np.ndarray) -> np.ndarray:
    K = np.tile(np.eye(3), (len(lens), 1, 1))
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 0, 1] = lens.T
    return K


# ---------------------------------------------------------------------------------------
# rotations: SQUAD on sign-aligned unit quaternions (wxyz)
# ---------------------------------------------------------------------------------------

def _squad(quats: np.ndarray, closed: bool, segment_of: np.ndarray, u: np.ndarray) -> np.ndarray:
    count = len(quats)
    inner = _squad_controls(quats, closed)
    a, b = quats[segment_of], quats[(segment_of + 1) % count]
    sa, sb = inner[segment_of], inner[(segment_of + 1) % count]
    # q and -q are the same rotation: take the end key (and its control) on the near side of the start.
    flip = np.where((a * b).sum(-1) < 0, -1.0, 1.0)[:, None]
    b, sb = b * flip, sb * flip
    u = u[:, None]
    return _slerp(_slerp(a, b, u), _slerp(sa, sb, u), 2 * u * (1 - u))


def _squad_controls(quats: np.ndarray, closed: bool) -> np.ndarray:
    """Shoemake's inner control quaternion of each key, which makes SQUAD's angular velocity continuous."""
    if closed:
        before, after = np.roll(quats, 1, 0), np.roll(quats, -1, 0)
    else:  # the ends: a mirrored neighbour, whose control is the key itself
        before = np.concatenate([quats[1:2], quats[:-1]])
        after = np.concatenate([quats[1:], quats[-2:-1]])
    to_after = _log(canonical_quat(quat_multiply(_conjugate(quats), after)))
    to_before = _log(canonical_quat(quat_multiply(_conjugate(quats), before)))
    controls = quat_multiply(quats, _exp(-(to_after + to_before) / 4))
    if not closed:
        controls[0], controls[-1] = quats[0], quats[-1]
    return controls


def _slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """a (a* b)^t: the great arc from a to b as the signs given say (no flipping to the short way,
    so that SQUAD stays continuous)."""
    return quat_multiply(a, _exp(t * _log(quat_multiply(_conjugate(a), b))))


def _conjugate(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _log(q: np.ndarray) -> np.ndarray:
    """Unit quaternion -> (..., 3) half rotation vector (q = exp(v))."""
    vector = q[..., 1:]
    length = np.linalg.norm(vector, axis=-1, keepdims=True)
    angle = np.arctan2(length, q[..., :1])
    return vector * np.where(length > 1e-12, angle / np.where(length > 1e-12, length, 1.0), 1.0)


def _exp(v: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    scale = np.where(angle > 1e-12, np.sin(angle) / np.where(angle > 1e-12, angle, 1.0), 1.0)
    return np.concatenate([np.cos(angle), v * scale], -1)


def _any_perpendicular(axis: np.ndarray) -> np.ndarray:
    helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
    return np.cross(axis, helper)
