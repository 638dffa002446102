"""Image metrics against scikit-image, pose AUC on hand-made error lists, LPIPS loading."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from yonosplat.errors import InputError
from yonosplat.evaluation import lpips as lpips_module
from yonosplat.evaluation.metrics import psnr, ssim, to_batch
from yonosplat.evaluation.pose import auc_mean_accuracy, auc_trapezoid, pose_auc, pose_errors


def _image_pairs(seed: int = 0):
    """Smooth structured images plus noisy, shifted and darkened versions of them."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:48, 0:61] / 10.0
    base = np.stack([np.sin(xx + c) * np.cos(yy * (c + 1)) for c in range(3)]) * 0.4 + 0.5
    base = np.clip(base + 0.05 * rng.standard_normal(base.shape), 0, 1)
    noisy = np.clip(base + 0.08 * rng.standard_normal(base.shape), 0, 1)
    shifted = np.roll(base, 2, axis=2)
    darker = base * 0.7
    return np.stack([base, base, base]), np.stack([noisy, shifted, darker])


def _skimage_ssim(a: np.ndarray, b: np.ndarray) -> float:
    return structural_similarity(a, b, win_size=11, gaussian_weights=True, sigma=1.5, data_range=1.0, channel_axis=0)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_ssim_matches_skimage(dtype):
    targets, predictions = _image_pairs()
    ours = ssim(torch.tensor(predictions, dtype=dtype), torch.tensor(targets, dtype=dtype))
    expected = [_skimage_ssim(p, t) for p, t in zip(predictions, targets)]
    assert ours.shape == (3,)
    np.testing.assert_allclose(ours.double().numpy(), expected, atol=1e-4)
    # The three degradations are genuinely different, so a constant would not pass.
    assert max(expected) - min(expected) > 0.05


def test_ssim_of_identical_images_is_one():
    targets, _ = _image_pairs(1)
    value = ssim(torch.tensor(targets), torch.tensor(targets))
    np.testing.assert_allclose(value.numpy(), 1.0, atol=1e-9)


def test_psnr_matches_skimage_on_clipped_images():
    targets, predictions = _image_pairs(2)
    # Out-of-range rendered values must be clipped before comparison.
    predictions = predictions.copy()
    predictions[0, 0, :5, :5] = 1.7
    predictions[1, 1, :5, :5] = -0.4
    ours = psnr(torch.tensor(predictions), torch.tensor(targets))
    expected = [peak_signal_noise_ratio(t, np.clip(p, 0, 1), data_range=1.0) for p, t in zip(predictions, targets)]
    np.testing.assert_allclose(ours.numpy(), expected, atol=1e-4)


def test_metrics_reject_mismatched_shapes():
    with pytest.raises(ValueError, match="differ in shape"):
        psnr(torch.zeros(1, 3, 16, 16), torch.zeros(1, 3, 16, 17))
    with pytest.raises(InputError, match="smaller than"):  # a user's images: a user error, not a bug
        ssim(torch.zeros(1, 3, 8, 8), torch.zeros(1, 3, 8, 8))


def test_to_batch_converts_uint8_hwc():
    image = np.full((4, 5, 3), 255, np.uint8)
    batch = to_batch(image)
    assert batch.shape == (1, 3, 4, 5) and float(batch.max()) == 1.0


# --- pose AUC -------------------------------------------------------------------------

def test_trapezoid_auc_on_hand_made_errors():
    # Errors 1, 2, 3, 4: recall climbs 0.25 per degree up to 4, then stays 1.
    # Area to 5 = 0.125 + 0.375 + 0.625 + 0.875 + 1 = 3.0 -> 0.6; to 10: 3 + 5 = 8 -> 0.8.
    auc = auc_trapezoid([4, 2, 3, 1], thresholds=(5, 10))
    assert auc[5] == pytest.approx(0.6)
    assert auc[10] == pytest.approx(0.8)
    # Errors 2 and 30 with threshold 10: rises to 0.5 at 2 (area 0.5), held at 0.5 to 10 (4.0).
    assert auc_trapezoid([30, 2], thresholds=(10,))[10] == pytest.approx(0.45)
    # Everything beyond the threshold: zero; everything at zero error: one.
    assert auc_trapezoid([25, 40], thresholds=(20,))[20] == 0.0
    assert auc_trapezoid([0, 0, 0], thresholds=(5,))[5] == pytest.approx(1.0)


def test_vggt_auc_is_mean_accuracy_over_integer_thresholds():
    # Errors 0.5 and 2.5 with t = 5: accuracies below 1..5 degrees are .5, .5, 1, 1, 1.
    assert auc_mean_accuracy([0.5, 2.5], thresholds=(5,))[5] == pytest.approx(0.8)
    keys = pose_auc([0.5, 2.5, 50], protocol="vggt")
    assert set(keys) == {"auc@5", "auc@10", "auc@20"}
    assert keys["auc@5"] == pytest.approx((1 / 3 + 1 / 3 + 2 / 3 * 3) / 5)


def _pose(rotation_deg: float, axis: str, translation) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    c2w = np.eye(4)
    c2w[:3, :3] = Rotation.from_euler(axis, rotation_deg, degrees=True).as_matrix()
    c2w[:3, 3] = translation
    return c2w


def test_pose_errors_known_rotation_and_direction():
    gt = np.stack([_pose(0, "y", [0, 0, 0]), _pose(0, "y", [1, 0, 0]), _pose(0, "y", [0, 0, 1])])
    # View 1 rotated by 7 degrees about its own y axis, view 2 moved sideways by 45 degrees.
    pred = gt.copy()
    pred[1] = gt[1] @ _pose(7, "y", [0, 0, 0])
    pred[2, :3, 3] = [1, 0, 1]
    errors = pose_errors(pred, gt)
    np.testing.assert_allclose(errors["rotation"], [7, 0], atol=1e-6)
    assert errors["translation"][1] == pytest.approx(45, abs=1e-6)
    # View 1's rotation also turns the direction to view 0 by 7 degrees in its frame.
    np.testing.assert_allclose(errors["translation"][0], 7, atol=1e-6)
    np.testing.assert_allclose(errors["error"], [7, 45], atol=1e-6)
    # A reversed translation direction counts as no error (folded at 90 degrees).
    flipped = gt.copy()
    flipped[1, :3, 3] = [-1, 0, 0]
    assert pose_errors(flipped, gt)["translation"][0] == pytest.approx(0, abs=1e-6)
    # Scale and a global rigid change of frame do not matter.
    frame = _pose(33, "x", [3, -2, 5])
    scaled = gt.copy()
    scaled[:, :3, 3] *= 4
    np.testing.assert_allclose(pose_errors(frame @ scaled, gt)["error"], 0, atol=1e-5)
    # The pairwise protocol looks at all three pairs.
    assert pose_errors(pred, gt, protocol="vggt")["error"].shape == (3,)
    with pytest.raises(ValueError, match="pose protocol"):
        pose_errors(pred, gt, protocol="colmap")


# --- LPIPS ----------------------------------------------------------------------------

def test_lpips_null_with_reason_when_trunk_missing(tmp_path, monkeypatch):
    monkeypatch.delenv(lpips_module.VGG16_ENV, raising=False)
    old = torch.hub.get_dir()
    torch.hub.set_dir(str(tmp_path / "empty_hub"))
    try:
        status = lpips_module.load_lpips(allow_download=False)
    finally:
        torch.hub.set_dir(old)
    assert status.model is None
    assert lpips_module.VGG16_FILE in status.reason and "not found" in status.reason


def test_lpips_missing_explicit_file_is_named(tmp_path):
    status = lpips_module.load_lpips(vgg_path=tmp_path / "nope.pth")
    assert status.model is None and "nope.pth" in status.reason


def test_lpips_head_file_loads_from_installed_package():
    path = lpips_module.lpips_head_path()
    assert path is not None and path.name == "vgg.pth"
    heads = torch.load(path, map_location="cpu", weights_only=True)
    assert [tuple(heads[f"lin{i}.model.1.weight"].shape)[1] for i in range(5)] == list(lpips_module.LAYER_CHANNELS)


def test_lpips_with_a_vgg_file_in_torchvision_layout(tmp_path):
    """A trunk file laid out like torchvision's (random values: we cannot download the real
    one here) loads exactly, and the metric behaves like a distance."""
    torch.manual_seed(0)
    donor = lpips_module.VGG16Features()
    state = {k: v.clone() for k, v in donor.state_dict().items()}
    state["classifier.0.weight"] = torch.zeros(4, 4)  # torchvision's file carries the classifier too
    trunk_file = tmp_path / lpips_module.VGG16_FILE
    torch.save(state, trunk_file)

    status = lpips_module.load_lpips(vgg_path=trunk_file)
    assert status.model is not None, status.reason
    metric = status.model
    for name, value in donor.state_dict().items():
        assert torch.equal(metric.trunk.state_dict()[name], value)
    heads = torch.load(lpips_module.lpips_head_path(), map_location="cpu", weights_only=True)
    for i, head in enumerate(metric.heads):
        assert torch.equal(head.data, heads[f"lin{i}.model.1.weight"].float())

    taps = metric.trunk(torch.rand(1, 3, 32, 32))
    assert [(t.shape[1], t.shape[-1]) for t in taps] == list(zip(lpips_module.LAYER_CHANNELS, (32, 16, 8, 4, 2)))

    a = torch.rand(2, 3, 32, 32)
    b = (a + 0.2 * torch.randn_like(a)).clamp(0, 1)
    same = metric(a, a)
    different = metric(a, b)
    assert torch.allclose(same, torch.zeros(2), atol=1e-6)
    assert bool((different > 0).all())
    assert torch.allclose(metric(b, a), different, rtol=1e-4)
    # Usable as a loss: gradients reach the prediction.
    pred = b.clone().requires_grad_(True)
    metric(pred, a).sum().backward()
    assert pred.grad is not None and float(pred.grad.abs().sum()) > 0


def test_lpips_rejects_a_file_of_the_wrong_network(tmp_path):
    bad = tmp_path / "resnet.pth"
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7)}, bad)
    status = lpips_module.load_lpips(vgg_path=bad)
    assert status.model is None and "VGG16" in status.reason


def test_lpips_equals_the_lpips_package_with_the_same_trunk(monkeypatch):
    """The lpips package is the reference. It needs torchvision only to build its VGG16
    trunk, so a minimal torchvision providing our trunk (same weights) lets it run here."""
    import sys
    import types

    torch.manual_seed(1)
    trunk = lpips_module.VGG16Features()
    models = types.ModuleType("torchvision.models")
    models.vgg16 = lambda pretrained=True, **kwargs: types.SimpleNamespace(features=trunk.features)
    torchvision = types.ModuleType("torchvision")
    torchvision.models = models
    before = set(sys.modules)
    monkeypatch.setitem(sys.modules, "torchvision", torchvision)
    monkeypatch.setitem(sys.modules, "torchvision.models", models)
    try:
        import lpips as reference_package

        reference = reference_package.LPIPS(net="vgg", verbose=False).eval()
    finally:
        for name in set(sys.modules) - before:  # forget the package built on the stand-in
            if name.startswith("lpips"):
                del sys.modules[name]
    heads = torch.load(lpips_module.lpips_head_path(), map_location="cpu", weights_only=True)
    ours = lpips_module.LPIPS({f"features.{k}": v for k, v in trunk.features.state_dict().items()}, heads)

    a = torch.rand(2, 3, 32, 48)
    b = (a + 0.3 * torch.randn_like(a)).clamp(0, 1)
    with torch.no_grad():
        expected = reference(a, b, normalize=True).flatten()
        got = ours(a, b)
    assert float(expected.min()) > 0
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-7)
