"""Target-pose alignment and post-optimisation through the real differentiable renderer,
on a synthetic scene of random Gaussians whose true cameras are known."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from yonosplat.errors import Cancelled, InputError
from yonosplat.evaluation.align import align_target_poses
from yonosplat.refine import pose_delta, post_optimize, refine_reconstruction, render_at
from yonosplat.core import Cameras, GaussianScene
from yonosplat.core.geometry import rotation_angle_deg
from yonosplat.core.sh import SH_C0
from yonosplat.reconstruction import Reconstruction

WIDTH, HEIGHT = 32, 24


def _scene(seed: int = 0, count: int = 250) -> GaussianScene:
    """Small opaque coloured blobs filling the view of the identity camera at depths 1 to 6
    (the depth spread separates sideways motion from turning)."""
    gen = torch.Generator().manual_seed(seed)
    depth = torch.rand(count, 1, generator=gen) * 5 + 1
    uv = (torch.rand(count, 2, generator=gen) - 0.5) * torch.tensor([1.3, 1.0])
    means = torch.cat([uv * depth, depth], dim=1)
    quats = torch.randn(count, 4, generator=gen)
    scales = (torch.rand(count, 3, generator=gen) * 0.04 + 0.03) * depth / 3
    opacities = torch.rand(count, generator=gen) * 0.4 + 0.6
    sh = (torch.rand(count, 1, 3, generator=gen) - 0.5) / SH_C0
    return GaussianScene(means, scales, quats, opacities, sh)


def _intrinsics(count: int) -> torch.Tensor:
    K = torch.tensor([[0.9 * WIDTH, 0, WIDTH / 2], [0, 0.9 * WIDTH, HEIGHT / 2], [0, 0, 1]])
    return K.expand(count, 3, 3).clone()


def _psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(-10 * torch.log10((a - b).pow(2).mean()))


def test_pose_delta_is_rigid_and_identity_at_zero():
    zero = torch.zeros(2, 3)
    assert torch.allclose(pose_delta(zero, zero), torch.eye(4).expand(2, 4, 4))
    delta = pose_delta(torch.tensor([[0.0, 0.0, np.pi / 2]]), torch.tensor([[1.0, 2.0, 3.0]]))[0]
    np.testing.assert_allclose(delta[:3, :3].numpy(), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    np.testing.assert_allclose(delta[:3, 3].numpy(), [1, 2, 3])


def test_alignment_shrinks_target_pose_error_five_fold():
    splats = _scene(count=150)
    true_c2w = torch.eye(4)[None]
    K = _intrinsics(1)
    with torch.no_grad():
        image = render_at(splats, true_c2w, K, WIDTH, HEIGHT)
    # About 3 degrees and 0.1 units (3% of the depth) off.
    start = true_c2w @ pose_delta(torch.tensor([[0.03, -0.04, 0.02]]), torch.tensor([[0.07, -0.05, 0.05]]))

    def errors(c2w):
        rot = float(rotation_angle_deg(c2w[0, :3, :3], true_c2w[0, :3, :3]))
        return rot, float((c2w[0, :3, 3] - true_c2w[0, :3, 3]).norm())

    fractions = []
    result = align_target_poses(splats, start, K, image, progress=lambda s, f: fractions.append(f))  # 100 steps, lr 0.005
    rot_before, trans_before = errors(start)
    rot_after, trans_after = errors(result.c2w)
    assert rot_after * 5 <= rot_before, (rot_before, rot_after)
    assert trans_after * 5 <= trans_before, (trans_before, trans_after)
    assert result.losses[-1] < result.losses[0] / 10
    assert fractions[-1] == pytest.approx(1.0) and len(fractions) == 100


def test_post_optimisation_raises_context_psnr():
    truth = _scene(1)
    c2w = torch.stack([torch.eye(4), torch.eye(4)])
    c2w[1, :3, 3] = torch.tensor([0.5, 0.0, 0.0])
    K = _intrinsics(2)
    with torch.no_grad():
        images = render_at(truth, c2w, K, WIDTH, HEIGHT)
    # A network-like estimate: centres, colours and the second camera somewhat off.
    gen = torch.Generator().manual_seed(5)
    noisy = GaussianScene(truth.means + 0.03 * torch.randn(truth.means.shape, generator=gen), truth.scales,
                          truth.rotations, truth.opacities, truth.sh + 0.3 * torch.randn(truth.sh.shape, generator=gen))
    start = c2w.clone()
    start[1] = c2w[1] @ pose_delta(torch.tensor([0.01, 0.015, 0.0]), torch.tensor([0.02, 0.0, -0.02]))
    with torch.no_grad():
        before = _psnr(render_at(noisy, start, K, WIDTH, HEIGHT), images)
    result = post_optimize(noisy, start, K, images, steps=30)
    with torch.no_grad():
        after = _psnr(render_at(result.splats, result.c2w, K, WIDTH, HEIGHT), images)
    assert after > before + 1.0, (before, after)
    assert torch.equal(result.c2w[0], start[0])  # view 0 anchors the frame
    assert not torch.equal(result.splats.means, noisy.means)


def _reconstruction(splats: GaussianScene, c2w: torch.Tensor, images: np.ndarray) -> Reconstruction:
    n = splats.means.shape[0]
    views = c2w.shape[0]
    K = _intrinsics(views).numpy()
    return Reconstruction(
        scene=splats.to_numpy(), cameras=Cameras.of_size(c2w.numpy(), K, WIDTH, HEIGHT),
        view_index=np.zeros(n, np.int32), predicted_focal=K[:, [0, 1], [0, 1]],
        model_intrinsics=K, model_size=(WIDTH, HEIGHT), images=images,
    )


def test_refine_reconstruction_improves_its_own_views_and_cancels():
    truth = _scene(2, count=150)
    c2w = torch.eye(4)[None]
    with torch.no_grad():
        rendered = render_at(truth, c2w, _intrinsics(1), WIDTH, HEIGHT)
    images = (rendered.clamp(0, 1) * 255).round().to(torch.uint8).numpy()
    off = GaussianScene(truth.means, truth.scales, truth.rotations, truth.opacities, truth.sh * 0.6)
    recon = _reconstruction(off, c2w, images)

    stages = []
    refined = refine_reconstruction(recon, steps=15, progress=lambda s, f: stages.append(s))
    report = refined.info["refine"]
    assert report["context_psnr_after"] > report["context_psnr_before"]
    assert refined.scene.sh.shape == recon.scene.sh.shape and not np.array_equal(refined.scene.sh, recon.scene.sh)
    assert stages and recon.info == {}  # the input is left untouched

    cancel = threading.Event()
    cancel.set()
    with pytest.raises(Cancelled):
        refine_reconstruction(recon, steps=5, cancel=cancel)
    with pytest.raises(InputError, match="expected 1 images"):
        refine_reconstruction(recon, images=np.zeros((2, HEIGHT, WIDTH, 3), np.uint8), steps=5)


def test_alignment_with_an_lpips_term(tmp_path):
    """The optional LPIPS term runs through the real LPIPS module (trunk file in torchvision's
    layout with random values: the real one cannot be downloaded here)."""
    from yonosplat.evaluation import lpips as lpips_module

    trunk = tmp_path / lpips_module.VGG16_FILE
    torch.save(lpips_module.VGG16Features().state_dict(), trunk)
    metric = lpips_module.load_lpips(vgg_path=trunk).model
    splats = _scene(3, count=100)
    true_c2w = torch.eye(4)[None]
    K = _intrinsics(1)
    with torch.no_grad():
        image = render_at(splats, true_c2w, K, WIDTH, HEIGHT)
    start = true_c2w @ pose_delta(torch.tensor([[0.02, 0.0, 0.0]]), torch.tensor([[0.05, 0.0, 0.0]]))
    result = align_target_poses(splats, start, K, image, steps=3, lpips_weight=0.5, lpips_model=metric)
    assert result.losses[-1] < result.losses[0]


def test_refine_a_real_reconstruction_from_the_network():
    """The path `yonosplat reconstruct --refine` takes: a network's Reconstruction, posed in
    the caller's frame and units, refined against its own input crops."""
    import dataclasses as dc

    from yonosplat import reconstruct
    from yonosplat.model import YoNoSplat, get_preset

    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = YoNoSplat(dc.replace(get_preset("tiny"), image_size=(28, 42))).eval()
    truth = _scene(4, count=200)
    c2w = torch.stack([torch.eye(4), torch.eye(4)])
    c2w[1, :3, 3] = torch.tensor([0.5, 0.0, 0.0])
    K = torch.tensor([[38.0, 0, 21], [0, 38.0, 14], [0, 0, 1]]).expand(2, 3, 3)
    with torch.no_grad():
        images = (render_at(truth, c2w, K, 42, 28).clamp(0, 1) * 255).round().to(torch.uint8).numpy()
    # Caller units ten times larger than the renders': the rates must follow the scale.
    poses = c2w.double().numpy()
    poses[:, :3, 3] *= 10
    recon = reconstruct(model, list(images), intrinsics=K.double().numpy(), c2w=poses)
    refined = refine_reconstruction(recon, steps=5)
    report = refined.info["refine"]
    assert report["context_psnr_after"] > report["context_psnr_before"]
    assert refined.num_gaussians == recon.num_gaussians
    np.testing.assert_allclose(refined.c2w[0], recon.c2w[0])  # view 0 anchors the frame
