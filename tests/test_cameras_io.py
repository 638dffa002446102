"""yonosplat.io.cameras: nerfstudio transforms.json and COLMAP text, read and written."""

from __future__ import annotations

import json

import numpy as np
import pytest

from yonosplat.errors import InputError
from yonosplat.io.cameras import (CameraFrame, match_frames, read_colmap_text, read_transforms, write_camera_files,
                                  write_colmap_text, write_transforms)
from yonosplat.core.geometry import quat_to_matrix
from yonosplat.core import Cameras, GaussianScene


def random_cameras(v, seed=0):
    rng = np.random.default_rng(seed)
    c2w = np.tile(np.eye(4), (v, 1, 1))
    c2w[:, :3, :3] = quat_to_matrix(rng.normal(size=(v, 4)))
    c2w[:, :3, 3] = rng.normal(size=(v, 3)) * 2
    Ks = np.tile(np.eye(3), (v, 1, 1))
    Ks[:, 0, 0], Ks[:, 1, 1] = rng.uniform(200, 400, v), rng.uniform(200, 400, v)
    Ks[:, 0, 2], Ks[:, 1, 2] = rng.uniform(100, 200, v), rng.uniform(80, 150, v)
    sizes = np.tile([[320, 240]], (v, 1))
    return c2w, Ks, sizes


def test_transforms_round_trip_and_opengl_axes(tmp_path):
    c2w, Ks, sizes = random_cameras(3)
    names = ["images/a.png", "images/b.png", "images/c.png"]
    path = write_transforms(tmp_path / "transforms.json", c2w, Ks, sizes, names)
    meta = json.loads(path.read_text())
    # Per-camera intrinsics differ, so they live in the frames.
    assert "fl_x" in meta["frames"][0] and meta["frames"][1]["w"] == 320
    stored = np.array(meta["frames"][1]["transform_matrix"])
    # OpenGL camera axes: y and z columns flipped, centre unchanged.
    np.testing.assert_allclose(stored[:3, 1], -c2w[1, :3, 1])
    np.testing.assert_allclose(stored[:3, 2], -c2w[1, :3, 2])
    np.testing.assert_allclose(stored[:3, 3], c2w[1, :3, 3])
    frames = read_transforms(path)
    assert [f.file_path for f in frames] == names
    assert frames[0].image_path == tmp_path / "images/a.png"
    for i, frame in enumerate(frames):
        np.testing.assert_allclose(frame.c2w, c2w[i], atol=1e-12)
        np.testing.assert_allclose(frame.K, Ks[i])
        assert (frame.width, frame.height) == (320, 240)


def test_shared_intrinsics_go_to_the_top_level(tmp_path):
    c2w, Ks, sizes = random_cameras(2)
    Ks[1] = Ks[0]
    meta = json.loads(write_transforms(tmp_path / "t.json", c2w, Ks, sizes, ["a.png", "b.png"]).read_text())
    assert meta["fl_x"] == Ks[0, 0, 0] and "fl_x" not in meta["frames"][0]


def test_reads_nerfstudio_variants(tmp_path):
    """Top-level intrinsics with a per-frame override, 3x4 matrices, camera_angle_x."""
    pose = np.eye(4)
    pose[:3, 3] = [1, 2, 3]
    meta = {
        "w": 100, "h": 80, "fl_x": 90.0, "cx": 50.0, "cy": 40.0, "k1": 0.0,
        "frames": [
            {"file_path": "./images/frame_00001.jpg", "transform_matrix": pose.tolist()},
            {"file_path": "images/frame_00002.jpg", "transform_matrix": pose[:3].tolist(), "fl_x": 95.0, "fl_y": 96.0},
        ],
    }
    (tmp_path / "t.json").write_text(json.dumps(meta))
    frames = read_transforms(tmp_path / "t.json")
    assert frames[0].K[1, 1] == 90.0  # fl_y defaults to fl_x
    assert frames[1].K[0, 0] == 95.0 and frames[1].K[1, 1] == 96.0
    np.testing.assert_allclose(frames[1].c2w, pose @ np.diag([1, -1, -1, 1]))
    meta = {"w": 200, "h": 200, "camera_angle_x": 2 * np.arctan(0.5),
            "frames": [{"file_path": "x.png", "transform_matrix": pose.tolist()}]}
    (tmp_path / "synthetic.json").write_text(json.dumps(meta))
    assert read_transforms(tmp_path / "synthetic.json")[0].K[0, 0] == pytest.approx(200.0)


@pytest.mark.parametrize("problem,message", [
    ("nan", "NaN or infinite"),
    ("scaled", "not a rigid transform"),
    ("mirrored", "not a rigid transform"),
    ("no_focal", "focal length missing"),
    ("no_size", "image size missing"),
    ("no_frames", "no 'frames'"),
])
def test_bad_transforms_name_file_and_frame(tmp_path, problem, message):
    good = np.eye(4).tolist()
    bad = np.eye(4)
    if problem == "nan":
        bad[0, 3] = np.nan
    if problem == "scaled":
        bad[:3, :3] *= 2
    if problem == "mirrored":
        bad[0, 0] = -1
    meta = {"w": 10, "h": 10, "fl_x": 10.0,
            "frames": [{"file_path": "ok.png", "transform_matrix": good},
                       {"file_path": "bad.png", "transform_matrix": bad.tolist()}]}
    if problem == "no_focal":
        del meta["fl_x"]
    if problem == "no_size":
        del meta["w"]
    if problem == "no_frames":
        meta["frames"] = []
    path = tmp_path / "transforms.json"
    path.write_text(json.dumps(meta).replace("NaN", "NaN"))
    with pytest.raises(InputError, match=message) as info:
        read_transforms(path)
    assert str(path) in str(info.value)
    if problem in ("nan", "scaled", "mirrored"):
        assert "frame 1 (bad.png)" in str(info.value)


def test_not_json_is_a_clear_error(tmp_path):
    (tmp_path / "t.json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        read_transforms(tmp_path / "t.json")


def test_colmap_text_round_trip(tmp_path):
    c2w, Ks, sizes = random_cameras(4, seed=3)
    names = ["b.png", "a.png", "d 2.png", "c.png"]
    points = np.random.default_rng(0).normal(size=(50, 3))
    colors = np.random.default_rng(1).uniform(size=(50, 3))
    folder = write_colmap_text(tmp_path / "sparse" / "0", c2w, Ks, sizes, names, points, colors)
    frames = read_colmap_text(folder)
    assert [f.file_path for f in frames] == sorted(names)
    for frame in frames:
        i = names.index(frame.file_path)
        np.testing.assert_allclose(frame.c2w, c2w[i], atol=1e-10)
        np.testing.assert_allclose(frame.K, Ks[i])
    # images.txt: qvec is the world-to-camera rotation (w, x, y, z) and tvec its translation.
    line = [l for l in (folder / "images.txt").read_text().splitlines() if l and not l.startswith("#")][0]
    words = line.split()
    w2c = np.linalg.inv(c2w[0])
    np.testing.assert_allclose(quat_to_matrix(np.array(words[1:5], float)), w2c[:3, :3], atol=1e-10)
    np.testing.assert_allclose(np.array(words[5:8], float), w2c[:3, 3], atol=1e-10)
    assert words[9] == "b.png"
    rows = [l.split() for l in (folder / "points3D.txt").read_text().splitlines() if not l.startswith("#")]
    assert len(rows) == 50
    np.testing.assert_allclose(np.array([r[1:4] for r in rows], float), points, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.array([r[4:7] for r in rows], int), np.round(colors * 255).astype(int))


def test_colmap_rejects_distorted_models(tmp_path):
    (tmp_path / "cameras.txt").write_text("1 OPENCV_FISHEYE 10 10 5 5 5 5 0 0 0 0\n")
    (tmp_path / "images.txt").write_text("")
    with pytest.raises(InputError, match="not supported"):
        read_colmap_text(tmp_path)


def test_write_camera_files_for_cameras_and_their_scene(tmp_path):
    c2w, Ks, sizes = random_cameras(2, seed=5)
    n = 30
    rng = np.random.default_rng(2)
    scene = GaussianScene(rng.normal(size=(n, 3)).astype(np.float32), np.ones((n, 3), np.float32),
                          np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)), np.full(n, 0.5, np.float32),
                          rng.normal(size=(n, 1, 3)).astype(np.float32))
    cameras = Cameras(c2w.astype(np.float32), Ks.astype(np.float32), sizes.astype(np.int32),
                      ["images/one.jpg", "images/two.jpg"])
    paths = write_camera_files(tmp_path, cameras, scene)
    assert paths["transforms"] == tmp_path / "transforms.json"
    frames = read_transforms(paths["transforms"])
    np.testing.assert_allclose(frames[1].c2w, c2w[1], atol=1e-6)
    colmap = read_colmap_text(tmp_path / "colmap" / "sparse" / "0")
    assert [f.file_path for f in colmap] == ["one.jpg", "two.jpg"]
    np.testing.assert_allclose(colmap[0].c2w, c2w[0], atol=1e-5)
    points = (tmp_path / "colmap" / "sparse" / "0" / "points3D.txt").read_text().splitlines()
    assert len([p for p in points if not p.startswith("#")]) == n
    assert isinstance(frames[0], CameraFrame)


def test_frames_match_images_by_relative_path_then_file_name_then_stem():
    frames = ["./left/a.png", "right/a.png", "b.jpg", "c", "d.001"]
    # Relative path first (a.png alone would be ambiguous), then file name, then stem.
    assert match_frames(frames, ["right/a.png", "left/a.png", "b.jpg"], "t.json") == [1, 0, 2]
    assert match_frames(frames, ["b.png", "c.jpg", "/data/d.001.png"], "t.json") == [2, 3, 4]
    assert match_frames(frames, ["d.png"], "t.json") == [4]  # the camera's own stem
    assert match_frames(["clip.avi#frame0003"], ["clip.avi#frame0003"], "t.json") == [0]


def test_ambiguous_or_missing_names_are_input_errors_naming_image_and_source():
    with pytest.raises(InputError, match=r"t\.json: image 'a\.png' matches 2 cameras by file name \(x/a\.png, y/a\.png\)"):
        match_frames(["x/a.png", "y/a.png"], ["a.png"], "t.json")
    with pytest.raises(InputError, match=r"matches 2 cameras by stem \(a\.jpg, a\.tif\)"):
        match_frames(["a.jpg", "a.tif"], ["a.png"], "t.json")
    with pytest.raises(InputError, match=r"images 'a\.png' and 'a\.jpg' both match camera 'a'"):
        match_frames(["a", "b"], ["a.png", "a.jpg"], "t.json")
    with pytest.raises(InputError) as info:
        match_frames(["a.png", "b.png"], ["a.png", "elsewhere.png"], "/x/t.json")
    message = str(info.value)
    assert "2 camera(s) in /x/t.json (a.png, b.png) do not match 2 image(s)" in message
    assert "no camera for elsewhere.png" in message and "order" not in message


def test_unmatched_names_pair_up_in_order_only_when_asked_and_counts_agree():
    assert match_frames(["b", "a"], ["p.png", "q.png"], "the selection", by_order=True) == [0, 1]
    with pytest.raises(InputError, match=r"2 camera\(s\) in the selection \(b, c\) do not match 3 image\(s\)") as info:
        match_frames(["b", "c"], ["p.png", "q.png", "r.png"], "the selection", by_order=True)
    assert "in the images' order" in str(info.value)
    with pytest.raises(InputError, match="no camera for p.png"):
        match_frames(["b", "a"], ["p.png", "q.png"], "t.json")
