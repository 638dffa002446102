"""load_model / reconstruct / checkpoints, with a real (tiny) network."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
import torch

import yonosplat
from yonosplat.checkpoint import load_checkpoint, save_checkpoint
from yonosplat.errors import Cancelled, CheckpointError, InputError
from yonosplat.model import YoNoSplat, get_preset


class _WritesAFileWhenUnpickled:
    """A pickle payload that would create `path` if the loader ran code from the file."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.fixture(scope="module")
def model():
    return yonosplat.load_model(preset="tiny", device="cpu")


@pytest.fixture(scope="module")
def images():
    rng = np.random.default_rng(0)
    return [rng.integers(0, 255, (60, 80, 3), dtype=np.uint8) for _ in range(3)]


def _small(model_size=(56, 56)):
    # A tiny network at a small input size keeps these tests fast.
    import dataclasses

    cfg = dataclasses.replace(get_preset("tiny"), image_size=model_size)
    torch.manual_seed(0)
    m = YoNoSplat(cfg).eval()
    m.info = {"name": "tiny test", "trained": False}
    return m


def _poses():
    poses = np.stack([np.eye(4)] * 3)
    poses[1, :3, 3] = [0.5, 0.0, 0.1]
    poses[2, :3, 3] = [1.0, 0.2, 0.0]
    angle = 0.3
    poses[2, :3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
    return poses


def test_untrained_preset_says_so(model):
    assert model.info["trained"] is False and "untrained" in model.info["name"]


def test_pose_free_result_lives_in_the_first_camera(images):
    recon = yonosplat.reconstruct(_small(), images, prune_threshold=0)
    assert recon.num_views == 3
    assert np.allclose(recon.c2w[0], np.eye(4), atol=1e-5)
    assert recon.num_gaussians == 3 * 56 * 56  # nothing pruned: one per pixel, network order
    assert np.array_equal(recon.view_index, np.repeat(np.arange(3), 56 * 56))
    assert recon.intrinsics.shape == (3, 3, 3) and recon.predicted_focal.shape == (3, 2)
    assert recon.images.shape == (3, 56, 56, 3)
    # The predicted intrinsics have their principal point at the centre of the crop.
    assert np.allclose(recon.model_intrinsics[:, :2, 2], 28.0)


def test_posed_result_follows_a_similarity_of_the_input_frame(images):
    model = _small()
    K = np.array([[70.0, 0, 41.0], [0, 72.0, 29.0], [0, 0, 1]])
    poses = _poses()
    a = yonosplat.reconstruct(model, images, intrinsics=[K] * 3, c2w=poses, prune_threshold=0)
    # Move and scale the whole rig: the reconstruction must move and scale with it.
    s, t = 3.0, np.array([2.0, -1.0, 5.0])
    c, d = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, -d, 0], [d, c, 0], [0, 0, 1.0]])
    moved = poses.copy()
    moved[:, :3, :3] = R @ poses[:, :3, :3]
    moved[:, :3, 3] = s * poses[:, :3, 3] @ R.T + t
    b = yonosplat.reconstruct(model, images, intrinsics=[K] * 3, c2w=moved, prune_threshold=0)
    assert np.allclose(b.c2w, moved, atol=1e-5)
    assert np.allclose(b.scene.means, s * a.scene.means @ R.T + t, atol=1e-3 * s)
    assert np.allclose(b.scene.covariances, s * s * R @ a.scene.covariances @ R.T, atol=1e-6)
    assert np.allclose(a.intrinsics, K, atol=1e-3)  # the given intrinsics are reported back
    # Moving the first result by the same similarity moves its Gaussians and its cameras together.
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = s * R, t
    c = a.transformed(M)
    assert np.allclose(c.c2w, b.c2w, atol=1e-5) and np.allclose(c.scene.means, b.scene.means, atol=1e-3 * s)
    assert np.array_equal(c.cameras.K, a.cameras.K) and c.cameras.names == a.cameras.names
    assert np.array_equal(c.view_index, a.view_index) and np.array_equal(a.c2w, poses.astype(np.float32))
    shear = np.eye(4)
    shear[0, 1] = 0.5
    with pytest.raises(InputError, match="scene.transformed"):  # cameras cannot shear: one line says how
        a.transformed(shear)


def test_pruning_drops_transparent_gaussians(images):
    model = _small()
    full = yonosplat.reconstruct(model, images, prune_threshold=0)
    threshold = float(np.median(full.scene.opacities))
    pruned = yonosplat.reconstruct(model, images, prune_threshold=threshold)
    assert pruned.num_gaussians == int((full.scene.opacities >= threshold).sum())
    assert bool((pruned.scene.opacities >= threshold).all())


@pytest.mark.parametrize(
    "poses, message",
    [
        (np.stack([np.eye(4)] * 3), "coincident"),
        (np.stack([np.eye(4) * np.array([2, 1, 1, 1])] * 3), "not a rigid transform"),
        (np.full((3, 4, 4), np.nan), "NaN"),
        (np.stack([np.eye(4)] * 2), "one 4x4"),
    ],
)
def test_impossible_poses_are_rejected(images, poses, message):
    with pytest.raises(InputError, match=message):
        yonosplat.reconstruct(_small(), images, c2w=poses)


def test_bad_intrinsics_name_the_view(images):
    K = np.array([[-5.0, 0, 40], [0, 70, 30], [0, 0, 1]])
    with pytest.raises(InputError, match="array 1"):
        yonosplat.reconstruct(_small(), images, intrinsics=[np.eye(3) * 50 + np.diag([0, 0, -49])] + [K, K])


def test_progress_and_cancel(images):
    stages = []
    yonosplat.reconstruct(_small(), images, progress=lambda s, f: stages.append(f))
    assert stages[0] == 0.0 and stages[-1] == 1.0 and stages == sorted(stages)
    cancel = threading.Event()

    def cancel_midway(stage, fraction):
        if fraction > 0.3:
            cancel.set()

    with pytest.raises(Cancelled):
        yonosplat.reconstruct(_small(), images, progress=cancel_midway, cancel=cancel)


def test_checkpoint_round_trip(tmp_path, images):
    model = _small()
    path = save_checkpoint(model, tmp_path / "m.safetensors", meta={"name": "unit", "trained": False})
    loaded = yonosplat.load_model(path, device="cpu")
    assert loaded.info["name"] == "unit" and loaded.cfg == model.cfg
    a = yonosplat.reconstruct(model, images, prune_threshold=0)
    b = yonosplat.reconstruct(loaded, images, prune_threshold=0)
    assert np.array_equal(a.scene.means, b.scene.means)
    # The folder layout works too.
    save_checkpoint(model, tmp_path / "folder")
    assert load_checkpoint(tmp_path / "folder")[0].cfg == model.cfg


def test_corrupt_and_mismatched_checkpoints(tmp_path):
    path = save_checkpoint(_small(), tmp_path / "m.safetensors")
    data = path.read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[: len(data) // 2])
    (tmp_path / "cut.json").write_text((tmp_path / "m.json").read_text())
    with pytest.raises(CheckpointError, match="cut.safetensors"):
        load_checkpoint(tmp_path / "cut.safetensors")
    config = json.loads((tmp_path / "m.json").read_text())
    config["config"]["embed_dim"] = 96  # another architecture: found from the tensors before anything is built
    (tmp_path / "m.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="embed_dim 96 .* does not belong to these tensors"):
        load_checkpoint(path)
    config["config"]["embed_dim"] = _small().cfg.embed_dim
    config["config"]["camera_dim"] = 96  # a width the pre-build check does not see: the tensors' shapes do
    (tmp_path / "m.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="mis-shaped"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "absent.safetensors")


def test_official_ckpt_loads_without_running_code_from_it(tmp_path):
    model = YoNoSplat(get_preset("tiny"))
    marker = tmp_path / "code-ran"
    payload = {
        "state_dict": {"encoder." + k: v for k, v in model.state_dict().items()},
        "hyper_parameters": {"cfg": _WritesAFileWhenUnpickled(marker)},
        "epoch": 3,
    }
    torch.save(payload, tmp_path / "official.ckpt")
    loaded, meta = load_checkpoint(tmp_path / "official.ckpt", preset="tiny")
    assert not marker.exists()
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in model.state_dict().items())
    assert meta["trained"] is True
    # Opting in unpickles everything (and so runs the payload).
    load_checkpoint(tmp_path / "official.ckpt", preset="tiny", trust=True)
    assert marker.exists()


def test_official_ckpt_of_the_wrong_layout_is_rejected(tmp_path):
    model = YoNoSplat(get_preset("tiny"))
    torch.save({"state_dict": {"encoder." + k: v for k, v in model.state_dict().items()}}, tmp_path / "x.ckpt")
    with pytest.raises(CheckpointError, match="another architecture"):
        load_checkpoint(tmp_path / "x.ckpt")  # built as the official layout
    torch.save({"state_dict": {"decoder.x": torch.zeros(1)}}, tmp_path / "y.ckpt")
    with pytest.raises(CheckpointError, match="not a YoNoSplat checkpoint"):
        load_checkpoint(tmp_path / "y.ckpt")


def test_bf16_loaded_model_runs_in_bf16_and_refuses_fp32(images):
    model = yonosplat.load_model(preset="tiny", device="cpu", dtype="bf16")
    assert model.matmul_dtype == torch.bfloat16
    result = yonosplat.reconstruct(model, images[:2], prune_threshold=0)
    assert result.info["dtype"] == "bfloat16"
    assert np.isfinite(result.scene.means).all()
    with pytest.raises(InputError, match="load it again with dtype=.fp32."):
        yonosplat.reconstruct(model, images[:2], dtype="fp32")
