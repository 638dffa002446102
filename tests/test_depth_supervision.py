"""Depth maps from the synthetic data engine, through the dataset, into the point-map loss."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from yonosplat.data import re10k
from yonosplat.data.dataset import SamplingConfig, ViewDataset
from yonosplat.data.procedural import camera_path, random_intrinsics, random_scene, raycast, write_procedural_dataset
from yonosplat.errors import InputError
from yonosplat.train.losses import pixel_plane_coords, pointmap_loss

from depth_checks import cross_view_depth_disagreement


def test_ray_cast_depth_is_the_camera_z_of_the_hit_points():
    rng = np.random.default_rng(3)
    scene = random_scene(rng)
    pose = camera_path(scene, rng, 4)[1]
    K = random_intrinsics(rng)
    _, hits, depth = raycast(scene, pose, K, 16, 12, return_hits=True, return_depth=True)
    w2c = np.linalg.inv(pose)
    camera_z = (hits @ w2c[:3, :3].T + w2c[:3, 3])[:, 2].reshape(12, 16)
    assert depth.shape == (12, 16) and depth.min() > 0
    np.testing.assert_allclose(depth, camera_z, rtol=1e-5, atol=1e-5)


def test_chunks_keep_depths_and_refuse_misshaped_ones(tmp_path):
    write_procedural_dataset(tmp_path, scenes=1, frames=3, size=(20, 14), seed=4, test_fraction=0.0)
    record = next(re10k.iter_scenes(tmp_path, "train"))
    assert record.has_depth
    depth = record.depths([2])[0]
    assert depth.shape == (14, 20) and depth.dtype == np.float32 and depth.min() > 0

    example = re10k.read_chunk(next((tmp_path / "train").glob("*.torch")))[0]
    example["depths"] = example["depths"][:2]  # one map short
    with pytest.raises(InputError, match="depths of shape"):
        re10k.write_chunk(tmp_path / "bad.torch", [example])

    no_depth = re10k.make_example("plain", [np.zeros((4, 4, 3), np.uint8)], np.eye(4)[None], np.eye(3)[None])
    assert "depths" not in no_depth and not re10k.record_from_example(no_depth).has_depth


@pytest.mark.parametrize("flip", [0.0, 1.0])
def test_sampled_depths_agree_between_views_after_crop_scale_and_flip(tmp_path, flip):
    """Points that one context view's depth puts in the normalised world project into
    another view at the depth that view's own map records: crop, scale and mirror of the
    depth maps match those of the images and cameras."""
    write_procedural_dataset(tmp_path, scenes=1, frames=8, size=(40, 30), seed=6, test_fraction=0.0)
    config = SamplingConfig(image_size=(24, 24), min_context=2, max_context=2, num_targets=1, min_frame_gap=2,
                            max_frame_gap=4, flip_probability=flip)
    sample = ViewDataset(tmp_path, config)[0]
    assert bool(sample["flipped"]) == (flip == 1.0)
    depth, K = sample["context_depth"], sample["context_K"]
    assert depth.shape == (2, 24, 24)
    relative = cross_view_depth_disagreement(sample)
    assert relative < 0.03, f"median relative depth disagreement {relative:.3f}"

    # The loss is ~0 for centres made from the depth itself, and the network's layout matches.
    local = torch.cat([pixel_plane_coords(K, 24, 24) * depth.reshape(2, -1, 1), depth.reshape(2, -1, 1)], dim=-1)
    assert float(pointmap_loss(local[None], depth[None], K[None])) < 1e-6


def test_pointmap_loss_measures_relative_error_and_skips_unknown_pixels():
    K = torch.tensor([[[0.8, 0, 0.5], [0, 0.8, 0.5], [0, 0, 1.0]]])
    depth = torch.full((1, 1, 4, 5), 2.0)
    truth = torch.cat([pixel_plane_coords(K, 4, 5) * 2.0, torch.full((1, 20, 1), 2.0)], dim=-1)[None]
    assert float(pointmap_loss(truth, depth, K)) == pytest.approx(0.0, abs=1e-7)
    farther = truth * 1.1  # 10 % too far along every ray: only the log-depth term counts
    assert float(pointmap_loss(farther, depth, K)) == pytest.approx(np.log(1.1), rel=1e-5)
    shifted = truth.clone()
    shifted[..., 0] += 0.2 * 2.0  # x/z off by 0.2 at depth 2
    assert float(pointmap_loss(shifted, depth, K)) == pytest.approx(0.2, rel=1e-5)
    # Pixels without depth (0) do not count, however wrong their prediction.
    depth_holes = depth.clone()
    depth_holes[..., 0, :] = 0
    wrong_where_unknown = truth.clone()
    wrong_where_unknown[..., :5, :] = 100.0
    assert float(pointmap_loss(wrong_where_unknown, depth_holes, K)) == pytest.approx(0.0, abs=1e-7)


def _train_tiny_on_synthetic_scenes(tmp_path, **options) -> list[dict]:
    """16 one-thread fp32 steps of the tiny preset on two synthetic scenes with depth; the
    rows of RUN/metrics.jsonl."""
    from yonosplat.train.loop import TrainSettings, train

    data = tmp_path / "data"
    write_procedural_dataset(data, scenes=2, frames=8, size=(56, 56), seed=8, test_fraction=0.0)
    settings = dict(out=str(tmp_path / "run"), data=[str(data)], steps=16, preset="tiny", image_size=(56, 56),
                    min_views=2, max_views=2, targets=1, min_gap=2, lr=2e-3, warmup=2, log_every=1,
                    save_every=0, dtype="fp32", depth_weight=1.0)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train(TrainSettings(**{**settings, **options}), progress=False)
    finally:
        torch.set_num_threads(before)
    return [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]


def test_training_with_the_depth_weight_logs_and_lowers_the_point_map_loss(tmp_path):
    rows = _train_tiny_on_synthetic_scenes(tmp_path)
    losses = [row["loss_depth"] for row in rows if "loss_depth" in row]
    assert len(losses) == 16
    assert np.mean(losses[-4:]) < 0.8 * np.mean(losses[:4])


def test_geometry_only_steps_render_nothing_and_train_only_the_geometric_heads(tmp_path):
    """--geometry-only: no rasterizer, no image or opacity loss; the pose and point-map
    losses train the network, and the Gaussian-parameter head gets no gradient at all."""
    from yonosplat.checkpoint import load_checkpoint
    from yonosplat.model import YoNoSplat, get_preset
    from yonosplat.train.loop import TrainSettings, train

    rows = _train_tiny_on_synthetic_scenes(tmp_path, max_views=3, pose_weight=1.0, geometry_only=True)
    torch.manual_seed(0)  # the run's initial weights (train seeds 0 before building the network)
    initial = YoNoSplat(get_preset("tiny")).state_dict()
    steps = [row for row in rows if "loss" in row]
    assert len(steps) == 16
    assert all(not np.isfinite(row["psnr"]) and "loss_mse" not in row and "loss_opacity" not in row for row in steps)
    assert np.mean([r["loss_depth"] for r in steps[-4:]]) < 0.8 * np.mean([r["loss_depth"] for r in steps[:4]])
    weights = load_checkpoint(tmp_path / "run")[0].state_dict()
    assert torch.equal(weights["gaussian_head.proj.weight"], initial["gaussian_head.proj.weight"])
    assert not torch.equal(weights["camera_head.fc_rot.weight"], initial["camera_head.fc_rot.weight"])
    assert not torch.equal(weights["point_head.proj.weight"], initial["point_head.proj.weight"])

    with pytest.raises(ValueError, match="--geometry-only"):
        train(TrainSettings(out=str(tmp_path / "run2"), data=[str(tmp_path / "data")], steps=2, preset="tiny",
                            geometry_only=True, pose_weight=0.0), progress=False)


def test_nerfstudio_depth_maps_are_read_in_scene_units_and_bad_ones_named(tmp_path):
    import cv2

    from yonosplat.data import nerfstudio

    images = [np.full((12, 16, 3), 100 + 20 * i, np.uint8) for i in range(3)]
    c2w = np.repeat(np.eye(4)[None], 3, 0)
    c2w[:, 0, 3] = [0.0, 0.5, 1.0]
    k = np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    folder = nerfstudio.write_scene(tmp_path / "scene", images, c2w, k)
    millimetres = (np.arange(12 * 16, dtype=np.uint16).reshape(12, 16) + 1000)
    (folder / "depth").mkdir()
    cv2.imwrite(str(folder / "depth" / "d0.png"), millimetres)
    cv2.imwrite(str(folder / "depth" / "d1.png"), millimetres)
    np.save(folder / "depth" / "d2.npy", np.full((12, 16), 2.5, np.float32))
    meta = json.loads((folder / "transforms.json").read_text())
    for i, frame in enumerate(meta["frames"]):
        frame["depth_file_path"] = f"depth/d{i}.{'npy' if i == 2 else 'png'}"
    meta["frames"][2]["depth_unit_scale_factor"] = 1.0  # metres already
    (folder / "transforms.json").write_text(json.dumps(meta))

    record = nerfstudio.read_scene(folder)
    assert record.has_depth
    np.testing.assert_allclose(record.depths([0])[0], millimetres / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(record.depths([2])[0], 2.5)
    config = SamplingConfig(image_size=(12, 16), min_context=2, max_context=2, num_targets=1, min_frame_gap=1,
                            max_frame_gap=2, flip_probability=0.0)
    sample = ViewDataset(folder, config)[0]
    assert sample["context_depth"].shape == (2, 12, 16) and float(sample["context_depth"].min()) > 0

    np.save(folder / "depth" / "d0.npy", np.ones((12, 12), np.float32))  # square map for a 16x12 image
    meta["frames"][0]["depth_file_path"] = "depth/d0.npy"
    (folder / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="aspect ratio"):
        ViewDataset(folder, config)[0]

    np.save(folder / "depth" / "d2.npy", np.array([{"not": "numbers"}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="d2.npy"):
        record.depths([2])
    (folder / "depth" / "d1.png").unlink()
    with pytest.raises(InputError, match="d1.png"):
        record.depths([1])
