"""Camera paths for synthetic scenes, in plain numpy (no bpy), so they can be tested alone; the
look-at pose is the backend's (yonosplat.core.geometry, numpy only).

World axes are Blender's: z up, metres. Every pose is a 4x4 camera-to-world matrix in
OpenCV camera axes (x right, y down, z forward); the Blender camera's matrix_world is
``c2w @ diag(1, -1, -1, 1)``.

Two kinds of path, after the two datasets the paper trains on:
  * ``walkthrough``: RealEstate10K-like, a camera carried forward through a room at eye
    height, turning slowly, with a little sway;
  * ``orbit``: DL3DV-like, a camera circling a centre of interest while looking at it.
"""

from __future__ import annotations

import numpy as np
from yonosplat.core.geometry import look_at

WORLD_UP = np.array([0.0, 0.0, 1.0])


def camera_pose(eye: np.ndarray, target: np.ndarray, roll_deg: float = 0.0) -> np.ndarray:
    """OpenCV camera-to-world pose at ``eye`` looking at ``target`` with z up, turned by
    ``roll_deg`` about the view direction."""
    eye = np.asarray(eye, float)
    forward = np.asarray(target, float) - eye
    up = WORLD_UP
    if np.linalg.norm(np.cross(forward, WORLD_UP)) < 1e-6 * np.linalg.norm(forward):
        up = np.cross([1.0, 0.0, 0.0], forward)  # looking straight up or down: the picture's x is world x
    c2w = look_at(eye, target, up)
    if roll_deg:
        angle = np.deg2rad(roll_deg)
        right, down = c2w[:3, 0].copy(), c2w[:3, 1].copy()
        c2w[:3, 0] = np.cos(angle) * right + np.sin(angle) * down
        c2w[:3, 1] = -np.sin(angle) * right + np.cos(angle) * down
    return c2w


def _direction(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    yaw, pitch = np.deg2rad(yaw_deg), np.deg2rad(pitch_deg)
    return np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])


def _smooth_noise(rng: np.random.Generator, n: int, amplitude: float) -> np.ndarray:
    """A slow random wiggle over n frames: two low-frequency sines with random phases."""
    t = np.linspace(0.0, 1.0, n)
    out = np.zeros(n)
    for freq in (0.5 + rng.random(), 1.5 + rng.random()):
        out += np.sin(2 * np.pi * (freq * t + rng.random()))
    return amplitude * out / 2


def _free_distance(point_xy: np.ndarray, direction_xy: np.ndarray, room_min, room_max) -> float:
    """Distance from a point inside the room's footprint to its walls along a direction."""
    direction = direction_xy / np.linalg.norm(direction_xy)
    limits = []
    for axis in range(2):
        if abs(direction[axis]) > 1e-9:
            wall = room_max[axis] if direction[axis] > 0 else room_min[axis]
            limits.append((wall - point_xy[axis]) / direction[axis])
    return float(min(limits))


def walkthrough(
    rng: np.random.Generator,
    room_min: np.ndarray,
    room_max: np.ndarray,
    n_frames: int,
    margin: float = 0.5,
) -> np.ndarray:
    """(n_frames, 4, 4) poses walking 0.8-2.5 m across a box room, turning at most ~40 deg.

    ``room_min``/``room_max`` are the inner corners of the room (floor at room_min[2]).
    """
    lo = np.asarray(room_min, float) + margin
    hi = np.asarray(room_max, float) - margin
    floor = float(room_min[2])
    for _ in range(1000):  # rejection-sample a start and end inside the room
        start, end = lo[:2] + rng.random(2) * (hi - lo)[:2], lo[:2] + rng.random(2) * (hi - lo)[:2]
        # Keep at least 1.5 m of room ahead of the last frame, so the clip does not end
        # staring into a wall from up close.
        if 0.8 <= np.linalg.norm(end - start) <= 2.5 and _free_distance(end, end - start, room_min, room_max) > 1.5:
            break
    else:  # a tiny room: walk along its longest side
        axis = int(np.argmax(hi[:2] - lo[:2]))
        start, end = (lo[:2] + hi[:2]) / 2, (lo[:2] + hi[:2]) / 2
        start[axis], end[axis] = lo[axis], hi[axis]
    heading = np.rad2deg(np.arctan2(*(end - start)[::-1]))
    eye_height = floor + rng.uniform(1.2, 1.8)
    look_offset = rng.uniform(-15, 15)  # people rarely look exactly where they walk
    turn = rng.uniform(-20, 20)  # a slow pan over the whole clip
    yaw = heading + look_offset + turn * np.linspace(-0.5, 0.5, n_frames) + _smooth_noise(rng, n_frames, 3.0)
    pitch = rng.uniform(-12, 4) + _smooth_noise(rng, n_frames, 2.0)
    roll = _smooth_noise(rng, n_frames, 1.5)
    t = np.linspace(0.0, 1.0, n_frames)
    t = t + _smooth_noise(rng, n_frames, 0.03) * np.sin(np.pi * t)  # uneven pace, ends fixed
    sideways = np.array([-(end - start)[1], (end - start)[0]]) / np.linalg.norm(end - start)
    sway = _smooth_noise(rng, n_frames, 0.05)
    bob = _smooth_noise(rng, n_frames, 0.02)
    poses = []
    for i in range(n_frames):
        xy = start + t[i] * (end - start) + sway[i] * sideways
        eye = np.array([xy[0], xy[1], eye_height + bob[i]])
        poses.append(camera_pose(eye, eye + _direction(yaw[i], pitch[i]), roll[i]))
    return np.stack(poses)


def orbit(
    rng: np.random.Generator,
    centre: np.ndarray,
    radius: float,
    n_frames: int,
    min_height: float | None = None,
    max_height: float | None = None,
) -> np.ndarray:
    """(n_frames, 4, 4) poses on an arc of 60-300 deg around ``centre``, looking at it.

    The radius and height drift a little along the arc; the look-at point wanders by a
    few percent of the radius, as a hand-held orbit would. Heights are clipped to
    [min_height, max_height] when given (a ceiling, a floor).
    """
    centre = np.asarray(centre, float)
    arc = rng.uniform(60, 300)
    azimuth = rng.uniform(0, 360) + rng.choice([-1, 1]) * np.linspace(0, arc, n_frames)
    elevation = rng.uniform(8, 40) + _smooth_noise(rng, n_frames, 5.0)
    radii = radius * (1 + _smooth_noise(rng, n_frames, 0.08))
    wander = radius * np.stack([_smooth_noise(rng, n_frames, 0.04) for _ in range(3)], axis=1)
    roll = _smooth_noise(rng, n_frames, 1.0)
    poses = []
    for i in range(n_frames):
        eye = centre + radii[i] * _direction(azimuth[i], elevation[i])
        if min_height is not None or max_height is not None:
            eye[2] = np.clip(eye[2], min_height if min_height is not None else -np.inf,
                             max_height if max_height is not None else np.inf)
        poses.append(camera_pose(eye, centre + wander[i], roll[i]))
    return np.stack(poses)


def intrinsics_for_fov(width: int, height: int, horizontal_fov_deg: float) -> np.ndarray:
    """3x3 pixel K with square pixels and the principal point at the image centre."""
    fx = 0.5 * width / np.tan(np.deg2rad(horizontal_fov_deg) / 2)
    return np.array([[fx, 0.0, width / 2], [0.0, fx, height / 2], [0.0, 0.0, 1.0]])
