"""The fast procedural scene engine used to train the bundled model."""

from __future__ import annotations

import dataclasses

import numpy as np

from yonosplat.data import re10k
from yonosplat.core.geometry import look_at
from yonosplat.data.procedural import (Y_UP, camera_path, make_scene_example, random_intrinsics, random_scene,
                                       raycast, write_procedural_dataset)


def _empty_room(rng):
    scene = random_scene(rng)
    return dataclasses.replace(scene, box_centres=np.zeros((0, 3)), box_half=np.zeros((0, 3)), box_yaw=np.zeros(0),
                               box_surfaces=[], sphere_centres=np.zeros((0, 3)), sphere_radii=np.zeros(0),
                               sphere_surfaces=[])


def test_rays_hit_the_room_walls_where_the_camera_model_says():
    rng = np.random.default_rng(0)
    scene = _empty_room(rng)
    c2w = look_at(np.zeros(3), np.array([0.0, 0.0, 1.0]), Y_UP)  # at the centre, looking along +z
    K = np.array([[0.6, 0, 0.5], [0, 0.6, 0.5], [0, 0, 1.0]])
    image, hits = raycast(scene, c2w, K, 16, 12, return_hits=True)
    assert image.shape == (12, 16, 3) and image.std() > 0
    # Every hit lies on the room box ...
    assert np.allclose(np.max(np.abs(hits) / scene.room, axis=1), 1.0, atol=1e-4)
    # ... and projects back into the pixel it came from (OpenCV pinhole, pixel centres at +0.5).
    w2c = np.linalg.inv(c2w)
    cam = hits @ w2c[:3, :3].T + w2c[:3, 3]
    u = K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]
    v = K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]
    ys, xs = np.meshgrid((np.arange(12) + 0.5) / 12, (np.arange(16) + 0.5) / 16, indexing="ij")
    assert np.allclose(u, xs.ravel(), atol=1e-4) and np.allclose(v, ys.ravel(), atol=1e-4)
    # Image rows grow downwards: the bottom row sees the floor (world y = -height).
    assert np.allclose(hits.reshape(12, 16, 3)[-1, :, 1], -scene.room[1], atol=1e-4)


def test_rays_parallel_to_walls_still_hit_the_room():
    """The centre ray of an odd-sized image along +z has x = y = 0 exactly: it must exit
    through the far wall (it used to hit nothing and leave a NaN pixel)."""
    scene = _empty_room(np.random.default_rng(1))
    c2w = look_at(np.zeros(3), np.array([0.0, 0.0, 1.0]), Y_UP)
    K = np.array([[0.6, 0, 0.5], [0, 0.6, 0.5], [0, 0, 1.0]])
    image, hits = raycast(scene, c2w, K, 5, 5, return_hits=True)
    assert np.isfinite(hits).all()
    centre = hits.reshape(5, 5, 3)[2, 2]
    assert np.allclose(centre[:2], 0, atol=1e-5) and np.isclose(abs(centre[2]), scene.room[2], atol=1e-4)


def test_scenes_and_cameras_are_reproducible_and_inside_the_room():
    a = make_scene_example(3, seed=5, frames=4, width=24, height=16)
    b = make_scene_example(3, seed=5, frames=4, width=24, height=16)
    assert all(np.array_equal(x.numpy(), y.numpy()) for x, y in zip(a["images"], b["images"]))
    assert np.array_equal(a["cameras"].numpy(), b["cameras"].numpy())
    rng = np.random.default_rng(1)
    for _ in range(5):
        scene = random_scene(rng)
        poses = camera_path(scene, rng, 8)
        assert np.all(np.abs(poses[:, :3, 3]) < scene.room)
        assert np.allclose(poses[:, :3, :3] @ poses[:, :3, :3].transpose(0, 2, 1), np.eye(3), atol=1e-6)
        K = random_intrinsics(rng)
        assert 0.5 < K[0, 0] < 1.1


def test_dataset_is_readable_as_re10k_chunks(tmp_path):
    counts = write_procedural_dataset(tmp_path, scenes=3, frames=3, size=(20, 14), seed=2, test_fraction=0.34)
    assert counts == {"test": 1, "train": 2}
    records = list(re10k.iter_scenes(tmp_path, "train"))
    assert len(records) == 2 and records[0].num_frames == 3
    assert records[0].images([0])[0].shape == (14, 20, 3)


def test_make_data_raycast_engine_writes_a_training_dataset(tmp_path):
    import subprocess
    import sys

    from yonosplat.data.dataset import detect_layout

    done = subprocess.run([sys.executable, "-m", "yonosplat.cli", "make-data", "--engine", "raycast", "--out",
                           str(tmp_path), "--scenes", "3", "--frames", "3", "--size", "28", "--format", "re10k",
                           "--test-fraction", "0.34"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert len(list(re10k.iter_scenes(tmp_path / "re10k", "train"))) == 2
    assert detect_layout(tmp_path)[0] == "re10k"


def test_scenes_rendered_by_several_processes_are_the_same(tmp_path):
    settings = dict(scenes=3, frames=2, size=(16, 12), seed=4, test_fraction=0.34, chunk_size=2)
    assert write_procedural_dataset(tmp_path / "one", **settings) == {"test": 1, "train": 2}
    assert write_procedural_dataset(tmp_path / "two", **settings, workers=2) == {"test": 1, "train": 2}
    for split in ("test", "train"):
        one, two = (list(re10k.iter_scenes(tmp_path / name, split)) for name in ("one", "two"))
        assert [r.key for r in one] == [r.key for r in two] and one
        for a, b in zip(one, two):
            assert np.array_equal(np.stack(a.images(range(2))), np.stack(b.images(range(2))))
            assert np.array_equal(a.c2w, b.c2w) and np.array_equal(a.intrinsics, b.intrinsics)


def test_make_data_workers_out_of_range_is_one_line(tmp_path, capsys):
    from yonosplat.cli import main

    assert main(["make-data", "--engine", "raycast", "--out", str(tmp_path), "--scenes", "2", "--workers", "0"]) == 2
    assert "--workers must be at least 1 (got 0)" in capsys.readouterr().err
    assert main(["make-data", "--out", str(tmp_path), "--scenes", "2", "--workers", "3"]) == 2
    assert "--workers applies to --engine raycast only" in capsys.readouterr().err
