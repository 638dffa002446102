"""Camera conventions and camera matching of the add-on (pure numpy; Blender itself is
checked in test_addon_blender.py, which projects through real Blender cameras)."""

from __future__ import annotations

import numpy as np
import pytest
from yonosplat.errors import InputError

from yonosplat_addon import camera_convert as cc
from yonosplat_addon import scene_cameras


def random_c2w(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = q, rng.normal(size=3)
    return m


def test_c2w_round_trip_and_axis_flip():
    rng = np.random.default_rng(0)
    c2w = random_c2w(rng)
    blender = cc.opencv_c2w_to_blender_matrix(c2w)
    # Blender cameras look down their -z: that must be OpenCV's +z (the viewing direction).
    np.testing.assert_allclose(-blender[:3, 2], c2w[:3, 2], atol=1e-12)
    np.testing.assert_allclose(cc.blender_matrix_to_opencv_c2w(blender), c2w, atol=1e-12)
    # An object scale on the Blender camera is ignored.
    scaled = blender.copy()
    scaled[:3, :3] *= 2.5
    np.testing.assert_allclose(cc.blender_matrix_to_opencv_c2w(scaled), c2w, atol=1e-12)


@pytest.mark.parametrize("width,height", [(640, 360), (300, 500), (256, 256)])
@pytest.mark.parametrize("fit", ["AUTO", "HORIZONTAL", "VERTICAL"])
def test_intrinsics_round_trip(width, height, fit):
    K = np.array([[0.9 * width, 0, 0.43 * width], [0, 0.9 * width, 0.58 * height], [0, 0, 1.0]])
    s = cc.intrinsics_to_blender(K, width, height)
    assert s.sensor_fit == "HORIZONTAL"
    np.testing.assert_allclose(
        cc.intrinsics_from_blender(s.lens, s.sensor_width, 24.0, "HORIZONTAL", s.shift_x, s.shift_y, width, height),
        K, atol=1e-9,
    )
    # The same physical camera described with another fit gives the same K: the lens and
    # the shifts are both measured against the fitted image side.
    fitted = {"AUTO": max(width, height), "HORIZONTAL": width, "VERTICAL": height}[fit]
    sensor_height = 20.0
    sensor = sensor_height if fit == "VERTICAL" else s.sensor_width
    lens = K[0, 0] * sensor / fitted
    shift_x, shift_y = s.shift_x * width / fitted, s.shift_y * width / fitted
    back = cc.intrinsics_from_blender(lens, s.sensor_width, sensor_height, fit, shift_x, shift_y, width, height)
    np.testing.assert_allclose(back, K, atol=1e-9)


def test_bad_intrinsics_are_named():
    with pytest.raises(ValueError, match="fx must be positive"):
        cc.intrinsics_to_blender(np.diag([0.0, 1.0, 1.0]), 10, 10)
    with pytest.raises(ValueError, match="3x3"):
        cc.intrinsics_to_blender(np.eye(4), 10, 10)
    with pytest.raises(ValueError, match="sensor_fit"):
        cc.intrinsics_from_blender(50, 36, 24, "DIAGONAL", 0, 0, 10, 10)


def test_zup_is_a_rotation_that_puts_image_up_on_plus_z():
    R = cc.ZUP_FROM_OPENCV[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)
    np.testing.assert_allclose(R @ [0, -1, 0], [0, 0, 1])  # OpenCV "up" (-y) becomes +Z
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 1, 0])  # camera 0 looks along +Y
    angle = cc.ZUP_ROTATION_X_RADIANS
    rx = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]])
    np.testing.assert_allclose(rx, R, atol=1e-12)


def snapshot(name, c2w=None):
    m = cc.opencv_c2w_to_blender_matrix(np.eye(4) if c2w is None else c2w)
    return scene_cameras.CameraSnapshot(name, tuple(map(tuple, m)), 50.0, 36.0, 24.0, "AUTO", 0.0, 0.0)


def test_matching_by_name_then_by_order_else_error():
    cams = [snapshot("b"), snapshot("a.jpg"), snapshot("c")]
    # By name: file name or stem, in image order.
    matched = scene_cameras.match_cameras(sorted(cams, key=lambda c: c.name), ["/x/c.png", "/x/a.jpg", "b.jpg"])
    assert [c.name for c in matched] == ["c", "a.jpg", "b"]
    # By order when names do not match but counts do.
    matched = scene_cameras.match_cameras(cams, ["p.png", "q.png", "r.png"])
    assert [c.name for c in matched] == ["b", "a.jpg", "c"]
    with pytest.raises(InputError, match=r"2 camera\(s\) in the selection \(b, c\) do not match 3 image\(s\)"):
        scene_cameras.match_cameras([snapshot("b"), snapshot("c")], ["p.png", "q.png", "r.png"])
    with pytest.raises(InputError, match="no camera is selected"):
        scene_cameras.match_cameras([], ["p.png"])


def test_poses_and_intrinsics_from_snapshots():
    rng = np.random.default_rng(1)
    c2w = random_c2w(rng)
    c2w_out, K = scene_cameras.poses_and_intrinsics([snapshot("a", c2w)], [(400, 300)], True, True)
    np.testing.assert_allclose(c2w_out[0], c2w, atol=1e-6)
    # AUTO fit, landscape: f = lens * W / sensor_width.
    np.testing.assert_allclose(K[0], [[50 * 400 / 36, 0, 200], [0, 50 * 400 / 36, 150], [0, 0, 1]], rtol=1e-6)
    none_c2w, only_K = scene_cameras.poses_and_intrinsics([snapshot("a", c2w)], [(400, 300)], False, True)
    assert none_c2w is None and only_K.shape == (1, 3, 3)


def test_projection_helper_matches_pinhole():
    K = np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]])
    np.testing.assert_allclose(cc.project_opencv(K, np.eye(4), [0.1, -0.2, 2.0]), [45.0, 20.0])
