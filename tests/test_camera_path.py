"""Camera paths (yonosplat.core.camera_path): keys reproduced exactly, no rotation flips,
smooth positions, periodic loops, orbits that look at their centre, one-line errors."""

from __future__ import annotations

import numpy as np
import pytest

from yonosplat.core.camera_path import CameraPath, interpolate_cameras, make_path, orbit_path, splat_center
from yonosplat.core.geometry import look_at, matrix_to_quat, rotation_angle_deg
from yonosplat.errors import InputError

WIDTH, HEIGHT = 64, 48
UP = np.array([0.0, -1.0, 0.0])  # OpenCV world: y points down


def intrinsics(fx, fy=None, cx=32.0, cy=24.0):
    return np.array([[fx, 0.0, cx], [0.0, fx if fy is None else fy, cy], [0.0, 0.0, 1.0]])


def walk_cameras():
    """Five cameras at uneven spacings, looking at points near the origin, with changing lenses."""
    eyes = np.array([[0.0, -0.2, -4.0], [1.0, -0.3, -3.8], [1.2, -0.25, -3.6], [3.0, -0.6, -2.0], [4.0, 0.1, 0.5]])
    targets = np.array([[0.0, 0, 0], [0.3, 0, 0], [0.2, 0.1, 0], [-0.2, 0, 0.3], [0.0, 0, 0]])
    c2w = np.stack([look_at(e, t, UP) for e, t in zip(eyes, targets)])
    K = np.stack([intrinsics(50), intrinsics(55, 54, 31, 25), intrinsics(60), intrinsics(80, 82, 33, 23),
                  intrinsics(70)])
    return c2w, K


def turning_cameras(degrees):
    """Cameras at one spot turning about their y axis by the given angles."""
    c2w = []
    for angle in np.radians(degrees):
        pose = np.eye(4)
        pose[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
        pose[:3, 3] = [0.1 * angle, 0.0, 0.0]
        c2w.append(pose)
    return np.stack(c2w), np.repeat(intrinsics(50)[None], len(degrees), 0)


def angle_steps(path: CameraPath, closed: bool = False) -> np.ndarray:
    rot = path.c2w[:, :3, :3]
    following = np.roll(rot, -1, 0) if closed else rot[1:]
    return rotation_angle_deg(rot[: len(following)], following)


def second_differences(values: np.ndarray, closed: bool) -> np.ndarray:
    flat = values.reshape(len(values), -1)
    if closed:
        return np.roll(flat, -1, 0) - 2 * flat + np.roll(flat, 1, 0)
    return flat[2:] - 2 * flat[1:-1] + flat[:-2]


@pytest.mark.parametrize("closed", [False, True])
def test_the_path_passes_through_each_camera_at_its_key_frame(closed):
    c2w, K = walk_cameras()
    path = interpolate_cameras(c2w, K, WIDTH, HEIGHT, frames_per_camera=7, closed=closed)
    assert len(path) == (5 * 7 if closed else 4 * 7 + 1)
    assert path.key_frames == [0, 7, 14, 21, 28]
    assert (path.width, path.height) == (WIDTH, HEIGHT)
    assert path.c2w.shape == (len(path), 4, 4) and path.K.shape == (len(path), 3, 3)
    for camera, frame in enumerate(path.key_frames):
        np.testing.assert_allclose(path.c2w[frame], c2w[camera], rtol=0, atol=1e-5)
        np.testing.assert_allclose(path.K[frame], K[camera], rtol=0, atol=1e-6)
    # Between keys the path moves: no frame but the keys equals a camera.
    others = np.setdiff1d(np.arange(len(path)), path.key_frames)
    distances = np.linalg.norm(path.c2w[others, None, :3, 3] - c2w[None, :, :3, 3], axis=-1)
    assert distances.min() > 1e-3
    assert np.allclose(path.c2w[:, 3], [0, 0, 0, 1])
    rot = path.c2w[:, :3, :3]
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)


@pytest.mark.parametrize("closed", [False, True])
def test_positions_rotations_and_lenses_have_no_kinks(closed):
    """A C1 path's second differences shrink with the square of the frame step; at a kink they
    would shrink only with the step itself. Keys at uneven spacings are the hard case."""
    c2w, K = walk_cameras()
    coarse = interpolate_cameras(c2w, K, WIDTH, HEIGHT, frames_per_camera=20, closed=closed)
    fine = interpolate_cameras(c2w, K, WIDTH, HEIGHT, frames_per_camera=40, closed=closed)
    for name, pick in (("position", lambda p: p.c2w[:, :3, 3]), ("rotation", lambda p: p.c2w[:, :3, :3]),
                       ("lens", lambda p: p.K)):
        ratio = (np.abs(second_differences(pick(fine), closed)).max()
                 / np.abs(second_differences(pick(coarse), closed)).max())
        assert ratio < 0.3, f"{name}: the largest second difference fell only by {ratio:.2f} when halving the step"
    # At a key the change of velocity is like that of the frames beside it (a speed jump would stand out).
    accel = np.linalg.norm(second_differences(fine.c2w[:, :3, 3], closed=True), axis=1)
    for key in fine.key_frames[1:-1] if not closed else fine.key_frames:
        beside = max(accel[key - 1], accel[(key + 1) % len(fine)])
        assert accel[key] <= 1.5 * beside, f"key frame {key}: {accel[key]:.3g} against {beside:.3g} beside it"


def test_rotations_never_flip_when_quaternion_signs_alternate():
    degrees = [0, 100, 200, 300, 400]
    c2w, K = turning_cameras(degrees)
    quats = matrix_to_quat(c2w[:, :3, :3])
    assert ((quats[1:] * quats[:-1]).sum(-1) < 0).any()  # the input really has sign changes
    path = interpolate_cameras(c2w, K, WIDTH, HEIGHT, frames_per_camera=10)
    steps = angle_steps(path)
    assert steps.max() < 12.0 and steps.min() > 8.0  # about 100 / 10 degrees per frame, always forward
    assert abs(steps.sum() - 400.0) < 1.0
    assert np.abs(np.diff(steps)).max() < 1.0


@pytest.mark.parametrize("closed", [False, True])
def test_cameras_170_degrees_apart_turn_the_short_way(closed):
    c2w, K = turning_cameras([0, 170])
    path = interpolate_cameras(c2w, K, WIDTH, HEIGHT, frames_per_camera=17, closed=closed)
    steps = angle_steps(path, closed)
    if closed:  # there and back along the same arc, easing in and out: 170 (3u^2 - 2u^3) degrees
        u = np.arange(1, 18) / 17
        np.testing.assert_allclose(np.cumsum(steps[:17]), 170.0 * (3 * u ** 2 - 2 * u ** 3), atol=1e-6)
        np.testing.assert_allclose(steps[17:], steps[:17], atol=1e-6)
    else:  # one slerp: ten degrees per frame
        np.testing.assert_allclose(steps, 10.0, atol=1e-6)


def test_a_closed_path_is_periodic():
    c2w, K = walk_cameras()
    path = interpolate_cameras(c2w, K, WIDTH, HEIGHT, frames_per_camera=30, closed=True)
    assert len(path) == 150 and path.key_frames[-1] == 120
    # No frame is special: starting the loop at camera 2 gives the same frames, shifted.
    shifted = interpolate_cameras(np.roll(c2w, -2, 0), np.roll(K, -2, 0), WIDTH, HEIGHT, frames_per_camera=30,
                                  closed=True)
    np.testing.assert_allclose(shifted.c2w, np.roll(path.c2w, -60, 0), atol=1e-12)
    np.testing.assert_allclose(shifted.K, np.roll(path.K, -60, 0), atol=1e-12)
    # Frame F-1 -> frame 0 is a step like the others: its speed and turn follow on from theirs.
    centres = path.c2w[:, :3, 3]
    speed = np.linalg.norm(np.roll(centres, -1, 0) - centres, axis=1)
    turn = angle_steps(path, closed=True)
    for steps in (speed, turn):
        assert abs(steps[0] - steps[-1]) <= np.abs(np.diff(steps)).max()
        assert 0.5 * steps[1:-1].min() <= steps[-1] <= 2.0 * steps[1:-1].max()


def test_coincident_camera_centres_give_a_standstill_not_nan():
    c2w, K = turning_cameras([0, 40, 80])
    c2w[1, :3, 3] = c2w[0, :3, 3]  # the first two cameras only turn
    for closed in (False, True):
        path = interpolate_cameras(c2w, K, WIDTH, HEIGHT, frames_per_camera=8, closed=closed)
        assert np.isfinite(path.c2w).all() and np.isfinite(path.K).all()
        np.testing.assert_allclose(path.c2w[:9, :3, 3], np.broadcast_to(c2w[0, :3, 3], (9, 3)), atol=1e-12)
        turn = angle_steps(path)[:8]
        assert turn.max() > 2.0  # it still turns there
        if not closed:  # evenly, the short way
            np.testing.assert_allclose(turn, 5.0, atol=1e-9)
    c2w_all, K_all = turning_cameras([0, 30])
    c2w_all[1, :3, 3] = c2w_all[0, :3, 3]
    path = interpolate_cameras(c2w_all, K_all, WIDTH, HEIGHT, frames_per_camera=4)
    assert np.isfinite(path.c2w).all()


def test_lenses_are_interpolated_between_keys():
    c2w, _ = turning_cameras([0, 20])
    K = np.stack([intrinsics(50, 52, 30, 22), intrinsics(90, 95, 34, 26)])
    path = interpolate_cameras(c2w, K, WIDTH, HEIGHT, frames_per_camera=10)
    fx = path.K[:, 0, 0]
    assert (np.diff(fx) > 0).all() and fx[0] == 50 and fx[-1] == 90
    np.testing.assert_allclose(path.K[5], [[70, 0, 32], [0, 73.5, 24], [0, 0, 1]], atol=1e-9)


def test_an_orbit_looks_at_its_centre_from_a_constant_distance():
    c2w, K = walk_cameras()
    center = np.array([0.1, 0.05, 0.2])
    path = orbit_path(center, c2w, K, WIDTH, HEIGHT, frames=36)
    assert len(path) == 36 and path.key_frames == []
    np.testing.assert_allclose(path.K, np.broadcast_to(K[0], (36, 3, 3)))
    eyes = path.c2w[:, :3, 3]
    to_center = (center - eyes) / np.linalg.norm(center - eyes, axis=1, keepdims=True)
    np.testing.assert_allclose((path.c2w[:, :3, 2] * to_center).sum(1), 1.0, atol=1e-12)
    distances = np.linalg.norm(eyes - center, axis=1)
    expected = np.linalg.norm(c2w[:, :3, 3] - center, axis=1).mean()
    np.testing.assert_allclose(distances, expected, rtol=1e-12)
    # Upright (no roll: x stays level) in the plane perpendicular to the cameras' mean up.
    up = -c2w[:, :3, 1].mean(0)
    up /= np.linalg.norm(up)
    np.testing.assert_allclose(path.c2w[:, :3, 0] @ up, 0.0, atol=1e-12)
    assert (-path.c2w[:, :3, 1] @ up > 0).all()
    heights = (eyes - center) @ up
    np.testing.assert_allclose(heights, ((c2w[:, :3, 3] - center) @ up).mean(), atol=1e-12)
    # It starts on camera 0's side, turns towards camera 1, and closes evenly.
    flat = lambda v: v - np.outer(v @ up, up)  # noqa: E731
    start, first = flat(eyes[:1] - center)[0], flat(c2w[:1, :3, 3] - center)[0]
    assert start @ first / (np.linalg.norm(start) * np.linalg.norm(first)) > 1 - 1e-12
    steps = np.linalg.norm(np.roll(eyes, -1, 0) - eyes, axis=1)
    np.testing.assert_allclose(steps, steps[0], rtol=1e-9)
    towards = flat(c2w[1:2, :3, 3] - center)[0]
    assert np.linalg.norm(flat(eyes[1:2] - center)[0] / np.linalg.norm(start) - towards / np.linalg.norm(towards)) \
        < np.linalg.norm(flat(eyes[-1:] - center)[0] / np.linalg.norm(start) - towards / np.linalg.norm(towards))


def test_make_path_builds_each_kind():
    c2w, K = walk_cameras()
    assert len(make_path("cameras", c2w, K, WIDTH, HEIGHT, frames_per_camera=3)) == 13
    assert len(make_path("loop", c2w, K, WIDTH, HEIGHT, frames_per_camera=3)) == 15
    assert len(make_path("orbit", c2w, K, WIDTH, HEIGHT, orbit_frames=10, center=np.zeros(3))) == 10
    with pytest.raises(InputError, match="needs a centre"):
        make_path("orbit", c2w, K, WIDTH, HEIGHT)
    with pytest.raises(InputError, match="choose one of cameras, loop, orbit"):
        make_path("spiral", c2w, K, WIDTH, HEIGHT)


def test_splat_center_ignores_far_floaters_and_transparent_splats():
    rng = np.random.default_rng(0)
    cluster = rng.normal([1.0, 2.0, 3.0], 0.1, (2000, 3))
    floaters = rng.uniform(500, 1000, (60, 3))
    means = np.concatenate([cluster, floaters])
    assert np.linalg.norm(means.mean(0) - [1, 2, 3]) > 10  # a mean would be pulled away
    np.testing.assert_allclose(splat_center(means), [1, 2, 3], atol=0.02)
    # Faint splats barely count: a dense but nearly transparent cloud elsewhere does not move it.
    faint = rng.normal([-5.0, 0.0, 0.0], 0.1, (3000, 3))
    opacities = np.concatenate([np.full(2000, 0.9), np.full(60, 0.9), np.full(3000, 0.01)])
    np.testing.assert_allclose(splat_center(np.concatenate([means, faint]), opacities), [1, 2, 3], atol=0.02)
    with_nan = np.concatenate([means, [[np.nan, 0, 0]]])
    np.testing.assert_allclose(splat_center(with_nan), splat_center(means))


@pytest.mark.parametrize("case, expected", [
    ("one camera", "a camera path needs at least 2 cameras, got 1"),
    ("nan pose", "camera path: camera 1's pose contains NaN"),
    ("scaled pose", "camera path: camera 2 is not a rigid transform"),
    ("zero focal", "camera path: camera 0 has focal length fx=0"),
    ("negative focal", "camera path: camera 1 has focal length fy=-3"),
    ("nan focal", "camera path: camera 1's intrinsics contain NaN"),
    ("frames per camera", "camera path: frames_per_camera 0 must be a whole number >= 1"),
    ("shapes", "camera path: needs camera-to-world matrices (N, 4, 4) and intrinsics (N, 3, 3)"),
])
def test_bad_input_gives_one_clear_line(case, expected):
    c2w, K = walk_cameras()
    fpc = 4
    if case == "one camera":
        c2w, K = c2w[:1], K[:1]
    elif case == "nan pose":
        c2w[1, 0, 3] = np.nan
    elif case == "scaled pose":
        c2w[2, :3, :3] *= 2
    elif case == "zero focal":
        K[0, 0, 0] = 0
    elif case == "negative focal":
        K[1, 1, 1] = -3
    elif case == "nan focal":
        K[1, 0, 2] = np.nan
    elif case == "frames per camera":
        fpc = 0
    elif case == "shapes":
        K = K[:3]
    with pytest.raises(InputError) as info:
        interpolate_cameras(c2w, K, WIDTH, HEIGHT, frames_per_camera=fpc)
    message = str(info.value)
    assert message.startswith(expected) and "\n" not in message


def test_bad_orbit_input_gives_one_clear_line():
    c2w, K = walk_cameras()
    with pytest.raises(InputError, match="^orbit: the centre must be 3 finite numbers"):
        orbit_path([0, np.nan, 0], c2w, K, WIDTH, HEIGHT)
    above = np.eye(4)[None].copy()
    above[0, :3, 3] = [0.0, -3.0, 0.0]  # upright, straight above the centre
    with pytest.raises(InputError, match="^orbit: the cameras sit on the centre or straight above"):
        orbit_path(np.zeros(3), above, K[:1], WIDTH, HEIGHT)
    flipped = c2w[:2].copy()
    flipped[1, :3, :3] = flipped[0, :3, :3] @ np.diag([-1.0, -1.0, 1.0])  # upside down: ups cancel
    with pytest.raises(InputError, match="^orbit: the cameras' up directions cancel out"):
        orbit_path(np.zeros(3), flipped, K[:2], WIDTH, HEIGHT)
    with pytest.raises(InputError, match="^camera path: orbit frames 1 must be a whole number >= 2"):
        orbit_path(np.zeros(3), c2w, K, WIDTH, HEIGHT, frames=1)
    with pytest.raises(InputError, match="^splat centre: no splat"):
        splat_center(np.full((3, 3), np.nan))
