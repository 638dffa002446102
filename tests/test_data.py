"""Dataset formats and training sampling, on real files written to a temporary folder."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch

from yonosplat.data import nerfstudio, re10k
from yonosplat.data.dataset import (SamplingConfig, ViewCountBatchSampler, ViewDataset, collate, detect_layout,
                                    list_scenes)
from yonosplat.data.sampling import farthest_point_sampling, sample_views
from yonosplat.errors import InputError
from yonosplat.core.geometry import max_pairwise_distance


def _look_at(eye, target):
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, np.cross(forward, right), forward, eye
    return c2w


def _orbit_cameras(frames, radius=4.0, arc=np.pi / 2):
    angles = np.linspace(0, arc, frames)
    return np.stack([_look_at(np.array([radius * np.cos(a), radius * np.sin(a), 1.0 + 0.2 * np.sin(3 * a)]),
                              np.zeros(3)) for a in angles])


def _project(c2w, k_pixels, point):
    cam = np.linalg.inv(c2w) @ np.append(point, 1.0)
    uvw = k_pixels @ cam[:3]
    return uvw[:2] / uvw[2]


def _dot_images(c2w, k_pixels, point, width, height):
    """Frames showing one bright Gaussian dot where ``point`` projects (pixel centres at +0.5)."""
    xs, ys = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    images = []
    for pose in c2w:
        u, v = _project(pose, k_pixels, point)
        blob = np.exp(-((xs - u) ** 2 + (ys - v) ** 2) / (2 * 2.5**2))
        images.append(np.repeat((blob * 255).round().astype(np.uint8)[..., None], 3, axis=2))
    return images


def _centroid(image_chw):
    weights = image_chw[0].numpy().astype(np.float64)
    ys, xs = np.mgrid[0:weights.shape[0], 0:weights.shape[1]]
    return np.array([(weights * (xs + 0.5)).sum(), (weights * (ys + 0.5)).sum()]) / weights.sum()


def _pixel_k(width, height, fov_deg=60.0, cx=None, cy=None):
    fx = 0.5 * width / np.tan(np.deg2rad(fov_deg) / 2)
    return np.array([[fx, 0, width / 2 if cx is None else cx], [0, fx, height / 2 if cy is None else cy], [0, 0, 1.0]])


def _normalised(k, width, height):
    return k * np.array([[1 / width], [1 / height], [1.0]])


# ----------------------------------------------------------------- RE10K chunks


def test_chunk_round_trip_keeps_images_cameras_and_index(tmp_path):
    rng = np.random.default_rng(0)
    c2w = _orbit_cameras(5)
    k = np.repeat(_normalised(_pixel_k(40, 30, cx=21.0, cy=14.0), 40, 30)[None], 5, 0)
    images = [rng.integers(0, 256, (30, 40, 3), dtype=np.uint8) for _ in range(5)]
    example = re10k.make_example("scene_a", images, c2w, k, timestamps=[10, 20, 30, 40, 50], url="u")
    chunk = re10k.write_chunk(tmp_path / "train" / "000000.torch", [example])
    re10k.write_index(tmp_path / "train", {"scene_a": chunk.name})

    loaded = re10k.read_chunk(chunk)
    assert loaded[0]["key"] == "scene_a" and loaded[0]["url"] == "u"
    assert loaded[0]["cameras"].dtype == torch.float32 and loaded[0]["cameras"].shape == (5, 18)
    assert loaded[0]["cameras"][:, 4:6].abs().max() == 0  # the two unused columns are zero
    c2w_back, k_back = re10k.decode_cameras(loaded[0]["cameras"])
    np.testing.assert_allclose(c2w_back, c2w, atol=2e-5)
    np.testing.assert_allclose(k_back, k, atol=1e-6)
    for original, stored in zip(images, loaded[0]["images"]):
        np.testing.assert_array_equal(re10k.decode_image(stored), original)  # PNG is lossless

    scenes = list(re10k.iter_scenes(tmp_path, "train"))
    assert [s.key for s in scenes] == ["scene_a"]
    assert scenes[0].timestamps.tolist() == [10, 20, 30, 40, 50]
    np.testing.assert_array_equal(scenes[0].load_image(3), images[3])
    assert re10k.read_index(tmp_path / "train") == {"scene_a": "000000.torch"}


def test_camera_rows_hold_world_to_camera_matrix():
    c2w = _orbit_cameras(2)
    k = np.repeat(np.eye(3)[None], 2, 0)
    rows = re10k.encode_cameras(c2w, k).numpy()
    w2c = np.linalg.inv(c2w)
    np.testing.assert_allclose(rows[:, 6:].reshape(2, 3, 4), w2c[:, :3], atol=1e-6)


def test_jpeg_images_decode_close_to_original(tmp_path):
    image = np.tile(np.linspace(0, 255, 64, dtype=np.uint8)[None, :, None], (48, 1, 3))
    decoded = re10k.decode_image(re10k.encode_image(image, "jpeg"))
    assert decoded.shape == image.shape and np.abs(decoded.astype(int) - image).mean() < 3


def test_corrupt_chunk_raises_error_naming_the_file(tmp_path):
    good = re10k.make_example("s", [np.zeros((8, 8, 3), np.uint8)] * 2, _orbit_cameras(2), np.repeat(np.eye(3)[None], 2, 0))
    path = re10k.write_chunk(tmp_path / "000000.torch", [good])
    truncated = tmp_path / "000001.torch"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(InputError, match="000001.torch.*damaged"):
        re10k.read_chunk(truncated)
    garbage = tmp_path / "000002.torch"
    garbage.write_bytes(b"not a chunk at all")
    with pytest.raises(InputError, match="000002.torch"):
        re10k.read_chunk(garbage)


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")  # torch notes the foreign pickle's protocol
def test_chunk_with_arbitrary_pickled_objects_is_refused(tmp_path):
    # A plain pickle of a class instance: loading it would import and construct foreign code.
    path = tmp_path / "evil.torch"
    with open(path, "wb") as handle:
        pickle.dump([{"key": "x", "payload": InputError("not a tensor")}], handle)
    with pytest.raises(InputError, match="evil.torch"):
        re10k.read_chunk(path)


def test_chunk_with_inconsistent_scene_is_rejected(tmp_path):
    example = re10k.make_example("s", [np.zeros((8, 8, 3), np.uint8)] * 3, _orbit_cameras(3), np.repeat(np.eye(3)[None], 3, 0))
    example["images"] = example["images"][:2]
    with pytest.raises(InputError, match="2 images"):
        re10k.write_chunk(tmp_path / "bad.torch", [example])


def test_damaged_image_bytes_error_names_scene_and_frame(tmp_path):
    example = re10k.make_example("s", [np.zeros((8, 8, 3), np.uint8)] * 2, _orbit_cameras(2), np.repeat(np.eye(3)[None], 2, 0))
    example["images"][1] = torch.zeros(40, dtype=torch.uint8)
    path = re10k.write_chunk(tmp_path / "c.torch", [example])
    record = re10k.record_from_example(re10k.read_chunk(path)[0], str(path))
    record.load_image(0)
    with pytest.raises(InputError, match="scene s frame 1"):
        record.load_image(1)


def test_eval_index_round_trip_and_validation(tmp_path):
    views = {"a": {"context": [0, 9], "target": [3, 4, 5]}, "b": {"context": [1, 2, 3], "target": [2]}}
    path = re10k.write_eval_index(tmp_path / "evaluation_index.json", views)
    assert re10k.read_eval_index(path) == views
    # Published indices mark unusable scenes as null: those are skipped.
    (tmp_path / "with_null.json").write_text(json.dumps({**views, "c": None}))
    assert re10k.read_eval_index(tmp_path / "with_null.json") == views
    (tmp_path / "bad.json").write_text(json.dumps({"a": {"context": [0, -1], "target": [1]}}))
    with pytest.raises(InputError, match="scene 'a' context"):
        re10k.read_eval_index(tmp_path / "bad.json")
    with pytest.raises(InputError, match="target"):
        re10k.write_eval_index(tmp_path / "x.json", {"a": {"context": [0]}})


# ----------------------------------------------------------------- nerfstudio


def test_nerfstudio_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    c2w = _orbit_cameras(4)
    k = _pixel_k(40, 30, cx=19.0, cy=16.0)
    images = [rng.integers(0, 256, (30, 40, 3), dtype=np.uint8) for _ in range(4)]
    nerfstudio.write_scene(tmp_path / "scene1", images, c2w, k)
    record = nerfstudio.read_scene(tmp_path / "scene1")
    assert record.key == "scene1" and record.num_frames == 4
    np.testing.assert_allclose(record.c2w, c2w, atol=1e-9)
    np.testing.assert_allclose(record.intrinsics, np.repeat(_normalised(k, 40, 30)[None], 4, 0), atol=1e-12)
    np.testing.assert_array_equal(record.load_image(2), images[2])


def test_nerfstudio_reader_converts_opengl_poses_and_sorts_frames(tmp_path):
    # Hand-written DL3DV-style file: the OpenGL camera looks down its -z axis.
    from PIL import Image

    (tmp_path / "images").mkdir()
    for name in ("frame_2.png", "frame_10.png"):
        Image.fromarray(np.full((20, 30, 3), 128, np.uint8)).save(tmp_path / "images" / name)
    gl = np.eye(4)
    gl[:3, 3] = [1, 2, 3]
    meta = {"fl_x": 30.0, "fl_y": 31.0, "cx": 15.0, "cy": 10.0, "w": 30, "h": 20,
            "frames": [{"file_path": "images/frame_10.png", "transform_matrix": gl.tolist()},
                       {"file_path": "images/frame_2.png", "transform_matrix": np.eye(4).tolist(), "fl_x": 60.0}]}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    record = nerfstudio.read_scene(tmp_path)
    # frame_2 sorts before frame_10 and keeps its own focal length
    np.testing.assert_allclose(record.intrinsics[0, 0, 0], 60.0 / 30)
    np.testing.assert_allclose(record.intrinsics[1, :2], [[1.0, 0, 0.5], [0, 31.0 / 20, 0.5]])
    # OpenCV forward (+z column) is OpenGL's -z: the camera looks along world -z
    np.testing.assert_allclose(record.c2w[1, :3, 2], [0, 0, -1])
    np.testing.assert_allclose(record.c2w[1, :3, 1], [0, -1, 0])
    np.testing.assert_allclose(record.c2w[1, :3, 3], [1, 2, 3])


def test_nerfstudio_missing_image_error_names_it(tmp_path):
    (tmp_path / "transforms.json").write_text(json.dumps(
        {"fl_x": 1, "w": 4, "h": 4, "frames": [{"file_path": "images/nope.png", "transform_matrix": np.eye(4).tolist()}]}))
    with pytest.raises(InputError, match="images/nope.png"):
        nerfstudio.read_scene(tmp_path)


# ----------------------------------------------------------------- sampling


def test_farthest_point_sampling_picks_spread_points():
    rng = np.random.default_rng(0)
    line = np.stack([np.linspace(0, 10, 41), np.zeros(41), np.zeros(41)], axis=1)
    picked = farthest_point_sampling(line, 3, [0], rng)
    assert sorted(picked) == [0, 20, 40]
    # A tight cluster and two far points: the far points come before cluster members.
    cluster = np.concatenate([rng.normal(0, 0.01, (20, 3)), [[5, 0, 0], [0, 5, 0]]])
    assert set(farthest_point_sampling(cluster, 3, [0], rng)[1:]) == {20, 21}


def test_sample_views_spans_window_and_targets_inside_span():
    rng = np.random.default_rng(3)
    centres = np.stack([np.linspace(0, 5, 50), np.zeros(50), np.zeros(50)], axis=1)
    for _ in range(20):
        context, targets = sample_views(centres, rng, num_context=4, num_targets=4, min_gap=10, max_gap=30)
        assert len(set(context.tolist())) == 4 and 10 <= context[-1] - context[0] <= 30
        assert np.all(np.diff(context) > 0)
        assert context[0] <= targets.min() and targets.max() <= context[-1]
        assert not set(targets.tolist()) & set(context.tolist())  # enough free frames: no overlap
        # FPS on a uniform line: after the two ends, the next view halves the span and the
        # last one halves one of the halves, so no gap exceeds half the span (+1 frame).
        assert np.diff(context).max() <= (context[-1] - context[0]) / 2 + 1
        three, _ = sample_views(centres, rng, num_context=3, num_targets=2, min_gap=10, max_gap=30)
        assert abs(three[1] - (three[0] + three[2]) / 2) <= 1


# ----------------------------------------------------------------- the dataset


@pytest.fixture()
def dot_dataset(tmp_path):
    """One RE10K scene and one nerfstudio scene whose frames show a dot at a known 3D point."""
    point = np.array([0.3, -0.2, 0.4])
    width, height = 96, 72
    k = _pixel_k(width, height, fov_deg=55.0, cx=50.0, cy=34.0)
    c2w = _orbit_cameras(12, radius=3.0, arc=np.pi / 3)
    images = _dot_images(c2w, k, point, width, height)
    example = re10k.make_example("ring", images, c2w, np.repeat(_normalised(k, width, height)[None], 12, 0))
    chunk = re10k.write_chunk(tmp_path / "re10k" / "train" / "000000.torch", [example])
    re10k.write_index(tmp_path / "re10k" / "train", {"ring": chunk.name})
    nerfstudio.write_scene(tmp_path / "ns" / "ring_ns", images, c2w, k)
    return tmp_path, point, c2w


def _config(**changes):
    base = dict(image_size=(48, 48), min_context=3, max_context=5, num_targets=4, min_frame_gap=4,
                max_frame_gap=11, flip_probability=0.5, seed=7)
    base.update(changes)
    return SamplingConfig(**base)


def test_layout_detection(dot_dataset, tmp_path_factory):
    root, _, _ = dot_dataset
    assert detect_layout(root / "re10k")[0] == "re10k"
    assert detect_layout(root / "re10k" / "train")[0] == "re10k"
    assert detect_layout(root / "ns")[0] == "nerfstudio"
    assert detect_layout(root / "ns" / "ring_ns")[0] == "nerfstudio"
    assert [r.key for r in list_scenes(root / "re10k")] == ["ring"]
    assert detect_layout(root) == ("re10k", root / "re10k" / "train")  # a make-data output folder
    empty = tmp_path_factory.mktemp("empty")
    with pytest.raises(InputError, match="no dataset found"):
        detect_layout(empty)


def test_sample_normalisation_and_shapes(dot_dataset):
    root, _, c2w_world = dot_dataset
    dataset = ViewDataset([root / "re10k", root / "ns"], _config())
    assert len(dataset) == 2
    for i in range(2):
        s = dataset[i]
        v = s["context_images"].shape[0]
        assert 3 <= v <= 5 and s["context_images"].shape[1:] == (3, 48, 48)
        assert s["target_images"].shape == (4, 3, 48, 48)
        assert 0 <= s["context_images"].min() and s["context_images"].max() <= 1
        torch.testing.assert_close(s["context_c2w"][0], torch.eye(4), atol=1e-5, rtol=0)
        torch.testing.assert_close(max_pairwise_distance(s["context_c2w"]), torch.tensor(1.0), atol=1e-5, rtol=0)
        # Same frame and scale for targets: relative poses to context view 0 match the world's, scaled.
        ctx0 = np.linalg.inv(c2w_world[s["context_indices"][0]])
        for t, frame in enumerate(s["target_indices"].tolist()):
            expected = ctx0 @ c2w_world[frame]
            if s["flipped"]:
                expected = np.diag([-1.0, 1, 1, 1]) @ expected @ np.diag([-1.0, 1, 1, 1])
            got = s["target_c2w"][t].double().numpy()
            np.testing.assert_allclose(got[:3, :3], expected[:3, :3], atol=1e-5)
            np.testing.assert_allclose(got[:3, 3] * float(s["scale"]), expected[:3, 3], atol=1e-4)
        assert float(s["near"]) == pytest.approx(0.1 / float(s["scale"]), rel=1e-6)
        assert float(s["far"]) == pytest.approx(100 / float(s["scale"]), rel=1e-6)


@pytest.mark.parametrize("which", ["re10k", "ns"])
def test_flip_keeps_reprojection_consistent(dot_dataset, which):
    """The dot's 3D point, mirrored, projects through the flipped cameras onto the dot in
    the flipped images; and it lands at the mirrored pixel of the unflipped sample."""
    root, point, c2w_world = dot_dataset
    plain = ViewDataset(root / which, _config(flip_probability=0.0))[0]
    flipped = ViewDataset(root / which, _config(flip_probability=1.0))[0]
    assert not plain["flipped"] and flipped["flipped"]
    assert torch.equal(plain["context_indices"], flipped["context_indices"])  # same draw otherwise
    torch.testing.assert_close(flipped["context_images"], plain["context_images"].flip(-1))

    scale = float(plain["scale"])
    to_normalised = np.linalg.inv(c2w_world[int(plain["context_indices"][0])])
    p = to_normalised @ np.append(point, 1.0)
    p_norm = np.append(p[:3] / scale, 1.0)
    p_flipped = np.diag([-1.0, 1, 1, 1]) @ p_norm
    for part in ("context", "target"):
        for v in range(plain[f"{part}_images"].shape[0]):
            k_plain = plain[f"{part}_K"][v].double().numpy() * np.array([[48], [48], [1.0]])
            k_flip = flipped[f"{part}_K"][v].double().numpy() * np.array([[48], [48], [1.0]])
            uv_plain = _project(plain[f"{part}_c2w"][v].double().numpy(), k_plain, p_norm[:3])
            uv_flip = _project(flipped[f"{part}_c2w"][v].double().numpy(), k_flip, p_flipped[:3])
            np.testing.assert_allclose(uv_flip, [48 - uv_plain[0], uv_plain[1]], atol=1e-4)
            # and the images agree with the cameras (crop, resize and K mapping included)
            np.testing.assert_allclose(_centroid(plain[f"{part}_images"][v]), uv_plain, atol=0.35)
            np.testing.assert_allclose(_centroid(flipped[f"{part}_images"][v]), uv_flip, atol=0.35)


def test_sampling_is_seeded_and_worker_safe(dot_dataset):
    root, _, _ = dot_dataset
    a, b = ViewDataset(root / "re10k", _config()), ViewDataset(root / "re10k", _config())
    first = a[0]
    b[0]  # order of access must not matter
    again = b[0]
    assert torch.equal(first["context_indices"], again["context_indices"])
    assert torch.equal(first["context_images"], again["context_images"])
    draws = set()
    for epoch in range(6):
        a.set_epoch(epoch)
        draws.add(tuple(a[0]["context_indices"].tolist()))
    assert len(draws) > 1  # new epochs draw new views


def test_collate_and_view_count_batches(dot_dataset):
    root, _, _ = dot_dataset
    dataset = ViewDataset([root / "re10k", root / "ns"], _config(min_context=2, max_context=5))
    single = collate([dataset[0]])
    assert single["context_images"].shape[0] == 1 and single["key"] == ["ring"]
    a, b = dataset[(0, 2)], dataset[(1, 4)]
    with pytest.raises(InputError, match="context view counts"):
        collate([a, b])
    sampler = ViewCountBatchSampler(len(dataset), batch_size=2, min_context=2, max_context=5, seed=1)
    loader = torch.utils.data.DataLoader(dataset, batch_sampler=sampler, collate_fn=collate)
    batch = next(iter(loader))
    assert batch["context_images"].shape[:2] == (2, next(iter(sampler))[0][1])
    assert batch["target_images"].shape == (2, 4, 3, 48, 48)


def test_bad_sampling_config_is_rejected(dot_dataset):
    root, _, _ = dot_dataset
    with pytest.raises(InputError, match="min"):
        ViewDataset(root / "re10k", _config(min_context=6, max_context=3))
    with pytest.raises(InputError, match="flip_probability"):
        ViewDataset(root / "re10k", _config(flip_probability=2.0))


def test_scene_without_baseline_gets_clear_error(tmp_path):
    # A camera that only turns: every window has coincident centres, so nothing can be normalised.
    c2w = _orbit_cameras(6)
    c2w[:, :3, 3] = [1.0, 2.0, 3.0]
    example = re10k.make_example("spin", [np.zeros((16, 16, 3), np.uint8)] * 6, c2w, np.repeat(np.eye(3)[None], 6, 0))
    re10k.write_chunk(tmp_path / "000000.torch", [example])
    dataset = ViewDataset(tmp_path, _config(image_size=(16, 16), min_context=2, max_context=2, num_targets=1,
                                            min_frame_gap=1, max_frame_gap=5))
    with pytest.raises(InputError, match="scene spin .*coincident"):
        dataset[0]
