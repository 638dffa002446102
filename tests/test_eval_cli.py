"""`yonosplat eval` end to end: a real subprocess, real chunk files written here, a tiny
random network saved as a real checkpoint, the real renderer and metrics."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from yonosplat.checkpoint import save_checkpoint
from yonosplat.data import re10k
from yonosplat.core import GaussianScene
from yonosplat.refine import render_at
from yonosplat.evaluation.table import metrics_table
from yonosplat.model import YoNoSplat, get_preset
from yonosplat.core.sh import SH_C0

BACKEND = Path(__file__).resolve().parents[1] / "backend"
WIDTH, HEIGHT = 64, 48  # stored frames; the network below takes 56x42 crops
MODEL_SIZE = (42, 56)  # (height, width), multiples of the 14-pixel patch


def _frames(seed: int, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Renders of random Gaussians from a camera sliding sideways and turning slightly."""
    gen = torch.Generator().manual_seed(seed)
    n = 300
    depth = torch.rand(n, 1, generator=gen) * 4 + 2
    uv = (torch.rand(n, 2, generator=gen) - 0.5) * torch.tensor([1.6, 1.2])
    splats = GaussianScene(means=torch.cat([uv * depth, depth], 1), rotations=torch.randn(n, 4, generator=gen),
                           scales=torch.rand(n, 3, generator=gen) * 0.1 + 0.08,
                           opacities=torch.rand(n, generator=gen) * 0.3 + 0.7,
                           sh=(torch.rand(n, 1, 3, generator=gen) - 0.5) / SH_C0)
    c2w = np.tile(np.eye(4), (count, 1, 1))
    for i in range(count):
        angle = np.radians(2.0 * i)
        c2w[i, :3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
        c2w[i, :3, 3] = [0.15 * i, 0.02 * i, 0.0]
    K_norm = np.array([[0.9, 0, 0.5], [0, 0.9 * WIDTH / HEIGHT, 0.5], [0, 0, 1]])
    K_pixels = torch.tensor(K_norm * [[WIDTH], [HEIGHT], [1]], dtype=torch.float32).expand(count, 3, 3)
    with torch.no_grad():
        images = render_at(splats, torch.tensor(c2w, dtype=torch.float32), K_pixels, WIDTH, HEIGHT)
    return (images.clamp(0, 1) * 255).round().to(torch.uint8).numpy(), c2w, np.tile(K_norm, (count, 1, 1))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("re10k")
    test = root / "test"
    examples = []
    for seed, key in enumerate(["scene_a", "scene_b"]):
        images, c2w, K = _frames(seed, 6)
        examples.append(re10k.make_example(key, list(images), c2w, K, fmt="png"))
    re10k.write_chunk(test / "000000.torch", examples)
    re10k.write_index(test, {"scene_a": "000000.torch", "scene_b": "000000.torch"})
    index = re10k.write_eval_index(root / "evaluation_index.json", {
        "scene_a": {"context": [0, 4], "target": [1, 3]},
        "scene_b": {"context": [0, 2, 5], "target": [4]},
    })
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = YoNoSplat(dataclasses.replace(get_preset("tiny"), image_size=MODEL_SIZE))
    checkpoint = save_checkpoint(model, root / "tiny.safetensors", meta={"note": "random weights for tests"})
    return root, index, checkpoint


def _run_eval(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(BACKEND), env.get("PYTHONPATH", "")])
    env["TORCH_HOME"] = str(tmp_path / "torch_home")  # an empty hub cache: no VGG16 weights
    env.pop("YONOSPLAT_VGG16_WEIGHTS", None)
    return subprocess.run([sys.executable, "-m", "yonosplat.cli", "eval", *args], capture_output=True, text=True,
                          env=env, timeout=600)


def _finite(value) -> bool:
    return isinstance(value, float) and math.isfinite(value)


def test_pose_free_eval_writes_metrics_table_and_images(dataset, tmp_path):
    root, index, checkpoint = dataset
    out = tmp_path / "out"
    done = _run_eval(tmp_path, "--data", str(root), "--index", str(index), "--out", str(out),
                     "--checkpoint", str(checkpoint), "--device", "cpu", "--align-steps", "2", "--save-images", "--rescale-targets")
    assert done.returncode == 0, done.stderr
    assert "eval" in done.stderr  # the tqdm bar

    metrics = json.loads((out / "metrics.json").read_text())
    mean = metrics["mean"]
    for name in ("psnr", "ssim", "auc@5", "auc@10", "auc@20"):
        assert _finite(mean[name]), (name, mean[name])
    assert 0 <= mean["auc@5"] <= mean["auc@10"] <= mean["auc@20"] <= 1
    assert mean["lpips"] is None and "vgg16-397923af.pth" in mean["lpips_unavailable"]
    assert mean["scenes"] == 2 and mean["targets"] == 3
    for stage in ("network_s", "align_s", "render_s", "metrics_s", "total_s"):
        assert mean["timings"][stage] > 0

    scene_a = metrics["scenes"]["scene_a"]
    assert set(scene_a["targets"]) == {"1", "3"}
    assert all(_finite(t["psnr"]) and -1 <= t["ssim"] <= 1 for t in scene_a["targets"].values())
    assert len(scene_a["pose_errors"]["error"]) == 1  # view 1 against view 0
    assert len(metrics["scenes"]["scene_b"]["pose_errors"]["error"]) == 2
    assert set(metrics["by_views"]) == {"2", "3"}

    table = (out / "table.md").read_text()
    assert "2 views PSNR↑" in table and "3 views PSNR↑" in table and "targets at predicted scale" in table
    assert scene_a["refine_lpips_weight"] == 0.0  # LPIPS unavailable: MSE alone, recorded
    assert f"{metrics['by_views']['2']['psnr']:.2f}" in table

    for scene, frame in (("scene_a", 1), ("scene_a", 3), ("scene_b", 4)):
        with Image.open(out / scene / f"{frame}.png") as image:
            assert image.size == (MODEL_SIZE[1], MODEL_SIZE[0])
    # The saved rendering is the one that was scored.
    rendered = np.asarray(Image.open(out / "scene_b" / "4.png"), dtype=np.float64) / 255
    assert rendered.std() > 0.01


def test_given_poses_predicted_intrinsics_post_opt_vggt(dataset, tmp_path, monkeypatch):
    from yonosplat.cli import main

    root, index, checkpoint = dataset
    out = tmp_path / "given"
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    # In-process through the same CLI entry point (the subprocess path is covered above).
    code = main(["eval", "--data", str(root / "test"), "--index", str(index), "--out", str(out),
                 "--checkpoint", str(checkpoint), "--device", "cpu", "--given-poses", "--predicted-intrinsics",
                 "--post-opt-steps", "1", "--pose-protocol", "vggt", "--limit", "1", "--align-lpips", "0"])
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert list(metrics["scenes"]) == ["scene_a"]
    assert _finite(metrics["mean"]["psnr"]) and metrics["mean"]["auc@5"] is None
    assert "post_opt_s" in metrics["scenes"]["scene_a"]["times"]
    assert metrics["settings"]["given_intrinsics"] is False
    assert not (out / "scene_a").exists()  # no --save-images


def test_bad_index_is_reported_with_the_scene(dataset, tmp_path, capsys, monkeypatch):
    from yonosplat.cli import main

    root, _, checkpoint = dataset
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    bad_index = re10k.write_eval_index(tmp_path / "bad.json", {"scene_a": {"context": [0, 40], "target": [1]}})
    code = main(["eval", "--data", str(root), "--index", str(bad_index), "--out", str(tmp_path / "o"),
                 "--checkpoint", str(checkpoint), "--device", "cpu", "--align-steps", "0"])
    message = capsys.readouterr().err
    assert code == 2 and "scene_a" in message and "40" in message
    assert main(["eval", "--data", str(root), "--index", str(tmp_path / "none.json"), "--out", str(tmp_path / "o"),
                 "--checkpoint", str(checkpoint)]) == 2
    assert "none.json" in capsys.readouterr().err
    elsewhere = re10k.write_eval_index(tmp_path / "other.json", {"scene_z": {"context": [0, 1], "target": [2]}})
    assert main(["eval", "--data", str(root), "--index", str(elsewhere), "--out", str(tmp_path / "o"),
                 "--checkpoint", str(checkpoint)]) == 2
    assert "none of the 1 scenes" in capsys.readouterr().err
    good_index = re10k.write_eval_index(tmp_path / "good.json", {"scene_a": {"context": [0, 4], "target": [1]}})
    assert main(["eval", "--data", str(root), "--index", str(good_index), "--out", str(tmp_path / "o"),
                 "--checkpoint", str(checkpoint), "--align-lpips", "0.1"]) == 2
    assert "--align-lpips needs the LPIPS weights" in capsys.readouterr().err


def test_target_start_poses_follow_the_predicted_frame_and_scale():
    from scipy.spatial.transform import Rotation

    from yonosplat.evaluation.novel_views import _target_start_poses

    rng = np.random.default_rng(3)
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, :3, :3] = Rotation.random(4, random_state=3).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(4, 3)) * 5
    context, targets = poses[:2], poses[2:]
    baseline = np.linalg.norm(context[1, :3, 3] - context[0, :3, 3])
    # A perfect prediction in view 0's frame at half the ground-truth baseline.
    predicted = np.linalg.inv(context[0]) @ context
    predicted[:, :3, 3] *= 0.5 / baseline
    expected = np.linalg.inv(context[0]) @ targets
    expected[:, :3, 3] /= baseline  # the official protocol: normalised ground truth
    np.testing.assert_allclose(_target_start_poses(context, targets), expected, atol=1e-9)
    expected[:, :3, 3] *= 0.5  # --rescale-targets: at the predicted baseline
    np.testing.assert_allclose(_target_start_poses(context, targets, predicted), expected, atol=1e-9)


def test_table_combines_runs_by_view_count():
    runs = [
        {"model": "m", "settings": {"description": "pose-free", "pose_protocol": "noposplat"},
         "mean": {"scenes": 1}, "by_views": {"2": {"psnr": 20.123, "ssim": 0.5, "lpips": None, "auc@5": 0.25}}},
        {"model": "m", "settings": {"description": "given poses", "pose_protocol": "noposplat"},
         "mean": {"scenes": 1}, "by_views": {"8": {"psnr": 25.0, "ssim": 0.75, "lpips": 0.125}}},
    ]
    table = metrics_table(runs)
    assert "| m | pose-free | 20.12 | 0.500 | – |" in table
    assert "8 views LPIPS↓" in table and "0.125" in table
    assert "| m | pose-free | 25.0 | – | – | – | – | – |" in table  # AUC@5 0.25 -> 25.0 %
