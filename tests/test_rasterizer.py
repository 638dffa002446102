"""yonosplat.render.rasterize against a brute-force per-pixel reference, finite-difference
gradient checks, and the `yonosplat render` command run as a real subprocess.

Every test runs twice: with the pure-PyTorch reference rasterizer forced, and with
"auto" (the compiled numba rasterizer for float32 CPU tensors, torch for float64)."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from yonosplat.core.geometry import build_covariance
from yonosplat.errors import InputError
from yonosplat.render import rasterize as library_rasterize

SH_C0 = 0.28209479177387814
_BACKEND = {"name": "auto"}


@pytest.fixture(autouse=True, params=["torch", "auto"])
def rasterizer_backend(request, monkeypatch):
    monkeypatch.setitem(_BACKEND, "name", request.param)
    return request.param


def rasterize(*args, **kwargs):
    """The library's rasterize with the backend this test run is for (unless the test names one)."""
    kwargs.setdefault("backend", _BACKEND["name"])
    return library_rasterize(*args, **kwargs)


# ----------------------------------------------------------------------------------------
# Reference: every Gaussian evaluated at every pixel, one Gaussian at a time in depth
# order, written directly from the 3DGS rules (independent of the library's code paths).
# ----------------------------------------------------------------------------------------

def _reference_sh(coeffs, d):
    """Real SH (3DGS signs) evaluated explicitly per coefficient, degree <= 3."""
    x, y, z = d
    basis = [SH_C0]
    if coeffs.shape[0] >= 4:
        basis += [-0.4886025119029199 * y, 0.4886025119029199 * z, -0.4886025119029199 * x]
    if coeffs.shape[0] >= 9:
        basis += [1.0925484305920792 * x * y, -1.0925484305920792 * y * z,
                  0.31539156525252005 * (2 * z * z - x * x - y * y), -1.0925484305920792 * x * z,
                  0.5462742152960396 * (x * x - y * y)]
    if coeffs.shape[0] >= 16:
        basis += [-0.5900435899266435 * y * (3 * x * x - y * y), 2.890611442640554 * x * y * z,
                  -0.4570457994644658 * y * (4 * z * z - x * x - y * y),
                  0.3731763325901154 * z * (2 * z * z - 3 * x * x - 3 * y * y),
                  -0.4570457994644658 * x * (4 * z * z - x * x - y * y), 1.445305721320277 * z * (x * x - y * y),
                  -0.5900435899266435 * x * (x * x - 3 * y * y)]
    basis = np.array(basis)
    return np.maximum(basis @ coeffs[: len(basis)] + 0.5, 0.0)


def reference_render(means, covs, opacities, sh, viewmat, K, width, height, background, near=0.01):
    """Returns colour (H,W,3), alpha (H,W), expected depth (H,W) as float64 numpy."""
    means, covs, sh = (np.asarray(a, np.float64) for a in (means, covs, sh))
    opacities = np.asarray(opacities, np.float64)
    viewmat, K = np.asarray(viewmat, np.float64), np.asarray(K, np.float64)
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    centre = -R.T @ t
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    ys, xs = np.mgrid[0:height, 0:width]
    px, py = xs + 0.5, ys + 0.5
    colour = np.zeros((height, width, 3))
    depth_acc = np.zeros((height, width))
    trans = np.ones((height, width))
    done = np.zeros((height, width), bool)
    cam = means @ R.T + t
    for i in np.argsort(cam[:, 2], kind="stable"):
        x, y, z = cam[i]
        if z <= near:
            continue
        lim_x = (cx / fx + 0.15 * width / fx, (width - cx) / fx + 0.15 * width / fx)
        lim_y = (cy / fy + 0.15 * height / fy, (height - cy) / fy + 0.15 * height / fy)
        tx = z * min(max(x / z, -lim_x[0]), lim_x[1])
        ty = z * min(max(y / z, -lim_y[0]), lim_y[1])
        J = np.array([[fx / z, 0, -fx * tx / z**2], [0, fy / z, -fy * ty / z**2]])
        cov2 = J @ R @ covs[i] @ R.T @ J.T + 0.3 * np.eye(2)
        inv = np.linalg.inv(cov2)
        mx, my = fx * x / z + cx, fy * y / z + cy
        dx, dy = px - mx, py - my
        q = inv[0, 0] * dx * dx + 2 * inv[0, 1] * dx * dy + inv[1, 1] * dy * dy
        alpha = np.minimum(0.99, opacities[i] * np.exp(-0.5 * q))
        direction = means[i] - centre
        rgb = _reference_sh(sh[i], direction / np.linalg.norm(direction))
        # The sequential 3DGS loop body, applied to all pixels at once for this Gaussian.
        active = ~done & (alpha >= 1 / 255)
        test_t = trans * (1 - alpha)
        stop = active & (test_t < 1e-4)
        done |= stop
        use = active & ~stop
        colour += np.where(use[..., None], (trans * alpha)[..., None] * rgb, 0.0)
        depth_acc += np.where(use, trans * alpha * z, 0.0)
        trans = np.where(use, test_t, trans)
    alpha_img = 1 - trans
    colour = colour + trans[..., None] * np.asarray(background, np.float64)
    depth = depth_acc / np.maximum(alpha_img, 1e-10)
    return colour, alpha_img, depth


def random_scene(n, sh_degree, seed, dtype=torch.float32, spread=0.8, size=(0.03, 0.25)):
    gen = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=gen, dtype=dtype) * spread + torch.tensor([0, 0, 4.0], dtype=dtype)
    quats = torch.randn(n, 4, generator=gen, dtype=dtype)
    scales = size[0] + (size[1] - size[0]) * torch.rand(n, 3, generator=gen, dtype=dtype)
    opacities = 0.2 + 0.8 * torch.rand(n, generator=gen, dtype=dtype)
    sh = 0.6 * torch.randn(n, (sh_degree + 1) ** 2, 3, generator=gen, dtype=dtype)
    return means, quats, scales, opacities, sh


def look_at_viewmat(eye, target, dtype=torch.float32):
    eye, target = torch.tensor(eye, dtype=torch.float64), torch.tensor(target, dtype=torch.float64)
    forward = (target - eye) / (target - eye).norm()
    right = torch.linalg.cross(forward, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    right = right / right.norm()
    down = torch.linalg.cross(forward, right)
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, down, forward, eye
    return torch.linalg.inv(c2w).to(dtype)


def psnr(a, b):
    mse = float(np.mean((np.asarray(a) - np.asarray(b)) ** 2))
    return 10 * math.log10(1.0 / max(mse, 1e-20))


@pytest.fixture(params=["one_slab", "many_slabs"])
def slab_size(request, monkeypatch):
    """Run with the default depth-slab size and with tiny slabs (the early-termination path)."""
    from yonosplat.render import splatting

    if request.param == "many_slabs":
        monkeypatch.setattr(splatting, "_FIRST_SLAB_FRAGMENTS", 32)
    return request.param


@pytest.mark.parametrize("sh_degree,seed", [(1, 0), (3, 1)])
def test_matches_brute_force_reference(sh_degree, seed, slab_size):
    width, height = 40, 30
    means, quats, scales, opacities, sh = random_scene(120, sh_degree, seed)
    viewmats = torch.stack([look_at_viewmat([0.3, -0.2, 0.0], [0, 0, 4.0]), look_at_viewmat([1.5, 0.5, 1.0], [0, 0, 4.0])])
    Ks = torch.tensor([[48.0, 0, 19.0], [0, 50.0, 16.0], [0, 0, 1]]).expand(2, 3, 3).clone()
    backgrounds = torch.tensor([[0.1, 0.2, 0.3], [1.0, 1.0, 1.0]])
    colours, alphas, depths = rasterize(means, quats, scales, opacities, sh, viewmats, Ks, width, height,
                                        sh_degree=sh_degree, backgrounds=backgrounds)
    assert colours.shape == (2, height, width, 3) and alphas.shape == depths.shape == (2, height, width, 1)
    covs = build_covariance(scales.double(), quats.double())
    for cam in range(2):
        ref_c, ref_a, ref_d = reference_render(means, covs, opacities, sh, viewmats[cam], Ks[cam], width, height,
                                               backgrounds[cam])
        assert psnr(colours[cam], ref_c) >= 40, psnr(colours[cam], ref_c)
        assert psnr(alphas[cam, ..., 0], ref_a) >= 40
        drawn = ref_a > 0.05
        assert np.abs(depths[cam, ..., 0].numpy()[drawn] - ref_d[drawn]).max() < 1e-3
        # The scene really covers the image with view-dependent colour, so a match means something.
        assert drawn.mean() > 0.5


def test_early_termination_and_alpha_cap_follow_3dgs(slab_size):
    """Opaque splats stacked on one pixel: compositing stops by the 3DGS 1e-4 rule."""
    n = 12
    means = torch.tensor([[0.0, 0.0, 2.0 + 0.1 * i] for i in range(n)])
    covs = torch.eye(3).expand(n, 3, 3) * 0.05**2
    colors = torch.rand(n, 3, generator=torch.Generator().manual_seed(3))
    # Principal point on a pixel centre, so the splats peak exactly at pixel (4, 4).
    K = torch.tensor([[[20.0, 0, 4.5], [0, 20.0, 4.5], [0, 0, 1]]])
    sh = ((colors - 0.5) / SH_C0)[:, None, :]
    for opacity in (0.95, 0.7):
        opacities = torch.full((n,), opacity)
        colour, alpha, _ = rasterize(means, None, None, opacities, colors, torch.eye(4)[None], K, 9, 9, covars=covs)
        ref_c, ref_a, _ = reference_render(means, covs, opacities, sh, torch.eye(4), K[0], 9, 9, [0, 0, 0])
        np.testing.assert_allclose(colour[0].numpy(), ref_c, atol=1e-5)
        np.testing.assert_allclose(alpha[0, ..., 0].numpy(), ref_a, atol=1e-6)
    # With opacity 0.95 the alpha is 0.95 (0.99 cap when 1.0): 0.05^3 = 1.25e-4 stays above 1e-4,
    # the fourth would give 6.25e-6, so exactly the three nearest splats are drawn.
    opacities = torch.full((n,), 0.95)
    colour, alpha, _ = rasterize(means, None, None, opacities, colors, torch.eye(4)[None], K, 9, 9, covars=covs)
    weights = torch.tensor([0.95, 0.05 * 0.95, 0.05**2 * 0.95])
    np.testing.assert_allclose(colour[0, 4, 4].numpy(), (weights[:, None] * colors[:3]).sum(0).numpy(), atol=1e-6, rtol=1e-5)
    assert abs(float(alpha[0, 4, 4, 0]) - (1 - 0.05**3)) < 1e-6
    # Opacity 1.0 is capped at 0.99 (a single splat leaves T = 0.01).
    _, alpha, _ = rasterize(means[:1], None, None, torch.ones(1), colors[:1], torch.eye(4)[None], K, 9, 9,
                            covars=covs[:1])
    assert abs(float(alpha[0, 4, 4, 0]) - 0.99) < 1e-6


def test_culls_behind_near_and_beyond_far_and_outside():
    means = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, 0.005], [0.0, 0.0, 50.0], [100.0, 0.0, 2.0]])
    covs = torch.eye(3).expand(4, 3, 3) * 0.1
    K = torch.tensor([[[10.0, 0, 5.0], [0, 10.0, 5.0], [0, 0, 1]]])
    colour, alpha, depth = rasterize(means, None, None, torch.ones(4) * 0.9, torch.ones(4, 3), torch.eye(4)[None],
                                     K, 10, 10, covars=covs, far_plane=10.0)
    assert float(alpha.abs().max()) == 0.0 and float(depth.abs().max()) == 0.0
    # The same Gaussian at z=5 is drawn: the scene was culled, not broken.
    means[2, 2] = 5.0
    _, alpha, depth = rasterize(means, None, None, torch.ones(4) * 0.9, torch.ones(4, 3), torch.eye(4)[None],
                                K, 10, 10, covars=covs, far_plane=10.0)
    assert float(alpha.max()) > 0.5 and abs(float(depth[0, 5, 5, 0]) - 5.0) < 1e-4


def test_empty_and_invisible_scenes_and_per_camera_colours():
    K = torch.tensor([[[10.0, 0, 5.0], [0, 10.0, 5.0], [0, 0, 1]]])
    colour, alpha, depth = rasterize(torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0),
                                     torch.zeros(0, 3), torch.eye(4)[None], K, 10, 10,
                                     backgrounds=torch.tensor([[0.0, 1.0, 0.0]]))
    assert colour.shape == (1, 10, 10, 3) and float(alpha.abs().max()) == 0
    assert torch.equal(colour[0, 3, 4], torch.tensor([0.0, 1.0, 0.0]))
    # Nothing visible: backward still works and gives zero gradients.
    means = torch.tensor([[0.0, 0.0, -1.0]], requires_grad=True)
    colour, _, _ = rasterize(means, torch.tensor([[1.0, 0, 0, 0]]), torch.ones(1, 3), torch.ones(1), torch.ones(1, 3),
                             torch.eye(4)[None], K, 10, 10)
    colour.sum().backward()
    assert torch.equal(means.grad, torch.zeros(1, 3))
    # Per-camera colours with any channel count (here 1) when sh_degree is None.
    colors = torch.tensor([1.0, 2.0])[:, None, None].expand(2, 1, 1)
    colour, alpha, _ = rasterize(torch.tensor([[0.0, 0.0, 2.0]]), torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), 0.1),
                                 torch.full((1,), 0.5), colors, torch.eye(4).expand(2, 4, 4), K.expand(2, 3, 3), 10, 10)
    assert colour.shape == (2, 10, 10, 1)
    np.testing.assert_allclose(colour[1].numpy(), 2 * colour[0].numpy(), rtol=1e-6)
    np.testing.assert_allclose(colour[0, ..., 0].numpy(), alpha[0, ..., 0].numpy(), rtol=1e-6, atol=1e-7)


def test_cpu_never_uses_gsplat():
    means, quats, scales, opacities, sh = random_scene(4, 1, 0)
    with pytest.raises(ValueError, match="needs CUDA tensors"):
        rasterize(means, quats, scales, opacities, sh, torch.eye(4)[None], torch.eye(3)[None], 8, 8, sh_degree=1,
                  backend="gsplat")
    # Record every attempt to find or import gsplat while rendering on the CPU.
    class Recorder:
        asked = []

        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] == "gsplat":
                self.asked.append(name)
            return None

    recorder = Recorder()
    sys.meta_path.insert(0, recorder)
    sys.modules.pop("gsplat", None)
    try:
        for backend in ("auto", "torch"):
            rasterize(means, quats, scales, opacities, sh, torch.eye(4)[None], torch.eye(3)[None], 8, 8, sh_degree=1,
                      backend=backend)
    finally:
        sys.meta_path.remove(recorder)
    assert recorder.asked == []


def test_bad_shapes_give_clear_errors():
    means, quats, scales, opacities, sh = random_scene(4, 1, 0)
    K = torch.eye(3)[None]
    with pytest.raises(ValueError, match="opacities must be"):
        rasterize(means, quats, scales, opacities[:3], sh, torch.eye(4)[None], K, 8, 8, sh_degree=1)
    with pytest.raises(ValueError, match="SH coefficients"):
        rasterize(means, quats, scales, opacities, sh, torch.eye(4)[None], K, 8, 8, sh_degree=2)
    with pytest.raises(ValueError, match="either covars"):
        rasterize(means, None, None, opacities, sh, torch.eye(4)[None], K, 8, 8, sh_degree=1)
    with pytest.raises(ValueError, match="Ks must be"):
        rasterize(means, quats, scales, opacities, sh, torch.eye(4)[None], K.expand(2, 3, 3), 8, 8, sh_degree=1)


def test_rgb_mode_renders_the_same_colours_and_gradients_without_depth():
    """render_mode="RGB" (refinement's) drops the depth feature: colours, alphas and the
    gradients they give must be those of the default mode, and depths None."""
    means, quats, scales, opacities, sh = random_scene(200, 1, 3)
    viewmats = torch.stack([look_at_viewmat([0.2, 0.1, 0.0], [0, 0, 4.0]), look_at_viewmat([0.9, -0.3, 0.5], [0, 0, 4.0])])
    Ks = torch.tensor([[50.0, 0, 24.0], [0, 50.0, 18.0], [0, 0, 1]]).expand(2, 3, 3).clone()
    results = {}
    for mode in ("RGB+ED", "RGB"):
        leaf_means, leaf_sh = means.clone().requires_grad_(True), sh.clone().requires_grad_(True)
        colours, alphas, depths = rasterize(leaf_means, quats, scales, opacities, leaf_sh, viewmats, Ks, 48, 36,
                                            sh_degree=1, render_mode=mode)
        (colours.square().sum() + alphas.sum()).backward()
        results[mode] = (colours.detach(), alphas.detach(), depths, leaf_means.grad, leaf_sh.grad)
    assert results["RGB"][2] is None and results["RGB+ED"][2].shape == (2, 36, 48, 1)
    assert float(results["RGB"][1].mean()) > 0.3  # the scene is really drawn
    for index in (0, 1, 3, 4):
        torch.testing.assert_close(results["RGB"][index], results["RGB+ED"][index], rtol=1e-5, atol=1e-6)
    with pytest.raises(InputError, match=r"render_mode must be one of 'RGB\+ED', 'RGB'"):
        rasterize(means, quats, scales, opacities, sh, viewmats, Ks, 8, 8, sh_degree=1, render_mode="D")


def test_capped_slabs_equal_one_slab(monkeypatch):
    """A slab-size cap bounds the memory of a big render; the picture must not change."""
    from yonosplat.render import splatting

    means, quats, scales, opacities, sh = random_scene(300, 2, 5)
    viewmat = look_at_viewmat([0.2, 0.1, 0.0], [0, 0, 4.0])[None]
    K = torch.tensor([[[60.0, 0, 32.0], [0, 60.0, 24.0], [0, 0, 1]]])
    args = (means, quats, scales, opacities, sh, viewmat, K, 64, 48)
    whole = rasterize(*args, sh_degree=2)
    monkeypatch.setattr(splatting, "_FIRST_SLAB_FRAGMENTS", 64)
    monkeypatch.setattr(splatting, "MAX_SLAB_FRAGMENTS", 500)
    assert len(splatting._depth_slabs(torch.full((300,), 10))) > 5
    capped = rasterize(*args, sh_degree=2)
    for a, b in zip(whole, capped):
        np.testing.assert_allclose(a.numpy(), b.numpy(), atol=1e-6, rtol=1e-5)


# ----------------------------------------------------------------------------------------
# Finite-difference gradient checks (float64, a handful of Gaussians).
# ----------------------------------------------------------------------------------------

def _tiny_scene():
    means, quats, scales, opacities, sh = random_scene(6, 2, 11, dtype=torch.float64, spread=0.3, size=(0.15, 0.3))
    opacities = 0.3 + 0.6 * torch.rand(6, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    viewmat = look_at_viewmat([0.2, -0.1, 0.3], [0, 0, 4.0], dtype=torch.float64)[None]
    K = torch.tensor([[[14.0, 0, 6.0], [0, 15.0, 5.0], [0, 0, 1]]], dtype=torch.float64)
    background = torch.tensor([[0.2, 0.4, 0.6]], dtype=torch.float64)
    return means, quats, scales, opacities, sh, viewmat, K, background


@pytest.mark.parametrize("wrt,slabs", [(w, "one_slab") for w in
                                       ("means", "covars", "scales", "quats", "opacities", "sh", "viewmat")]
                         + [("means", "many_slabs"), ("opacities", "many_slabs")])
def test_gradients_match_finite_differences(wrt, slabs, monkeypatch):
    from yonosplat.render import splatting

    if slabs == "many_slabs":  # transmittance carried from slab to slab must differentiate too
        monkeypatch.setattr(splatting, "_FIRST_SLAB_FRAGMENTS", 8)
    means, quats, scales, opacities, sh, viewmat, K, background = _tiny_scene()
    covars = build_covariance(scales, quats)
    inputs = {"means": means, "covars": covars, "scales": scales, "quats": quats, "opacities": opacities,
              "sh": sh, "viewmat": viewmat}
    target = inputs[wrt].clone().requires_grad_(True)

    def render(x):
        args = dict(inputs, **{wrt: x})
        use_covars = wrt not in ("scales", "quats")
        colours, alphas, depths = rasterize(
            args["means"], args["quats"], args["scales"], args["opacities"], args["sh"], args["viewmat"], K, 12, 10,
            sh_degree=2, covars=args["covars"] if use_covars else None, backgrounds=background)
        return colours, alphas, depths

    colours, alphas, _ = render(target)
    assert float(alphas.detach().max()) > 0.5  # the Gaussians are really in view
    assert torch.autograd.gradcheck(render, (target,), eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=True)
    # A gradient that is identically zero would pass trivially; make sure it is not.
    grad, = torch.autograd.grad(colours.sum(), target)
    assert float(grad.abs().max()) > 1e-4


# ----------------------------------------------------------------------------------------
# `yonosplat render` (a real subprocess) and preview.png
# ----------------------------------------------------------------------------------------

def _small_ply_and_cameras(tmp_path):
    from yonosplat.io.cameras import write_transforms
    from yonosplat.io.ply import write_ply

    means, quats, scales, opacities, sh = random_scene(200, 1, 21, spread=0.4, size=(0.02, 0.1))
    write_ply(tmp_path / "scene.ply", means=means.numpy(), scales=scales.numpy(), rotations=quats.numpy(),
              opacities=opacities.numpy(), sh=sh.numpy())
    viewmats = [look_at_viewmat([0.0, 0.0, 0.0], [0, 0, 4.0]), look_at_viewmat([1.0, -0.5, 0.5], [0, 0, 4.0])]
    c2w = np.stack([np.linalg.inv(v.double().numpy()) for v in viewmats])
    Ks = np.array([[[40.0, 0, 24.0], [0, 40.0, 16.0], [0, 0, 1]], [[30.0, 0, 20.0], [0, 32.0, 15.0], [0, 0, 1]]])
    sizes = np.array([[48, 32], [40, 30]])
    write_transforms(tmp_path / "transforms.json", c2w, Ks, sizes, ["images/frame_a.jpg", "other/frame_b.png"])
    return tmp_path / "scene.ply", tmp_path / "transforms.json", c2w, Ks, sizes


def _run_cli(*args):
    return subprocess.run([sys.executable, "-m", "yonosplat.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=300)


def test_render_command_writes_one_png_per_frame(tmp_path):
    from PIL import Image

    from yonosplat.io.ply import read_ply

    ply, cams, c2w, Ks, sizes = _small_ply_and_cameras(tmp_path)
    result = _run_cli("render", "--ply", ply, "--cameras", cams, "--out", tmp_path / "out", "--device", "cpu")
    assert result.returncode == 0, result.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["frame_a.png", "frame_b.png"]
    cloud = read_ply(ply)
    for name, i in (("frame_a.png", 0), ("frame_b.png", 1)):
        image = np.asarray(Image.open(tmp_path / "out" / name))
        assert image.shape == (sizes[i][1], sizes[i][0], 3)
        expected, _, _ = rasterize(torch.tensor(cloud.means), torch.tensor(cloud.rotations), torch.tensor(cloud.scales),
                                   torch.tensor(cloud.opacities), torch.tensor(cloud.sh),
                                   torch.tensor(np.linalg.inv(c2w[i]), dtype=torch.float32)[None],
                                   torch.tensor(Ks[i], dtype=torch.float32)[None], int(sizes[i][0]), int(sizes[i][1]),
                                   sh_degree=1)
        expected = (expected[0].clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy()
        assert np.abs(image.astype(int) - expected.astype(int)).max() <= 1
        assert image[0, 0].tolist() == [0, 0, 0]  # black background by default
        assert image.mean() > 10  # and the scene is there
    assert "frames/s" in result.stdout

    # In-process through the same entry point (saves a second torch start-up).
    from yonosplat.cli import main

    assert main(["render", "--ply", str(ply), "--cameras", str(cams), "--out", str(tmp_path / "white"),
                 "--background", "1,1,1"]) == 0
    assert np.asarray(Image.open(tmp_path / "white" / "frame_a.png"))[0, 0].tolist() == [255, 255, 255]


def test_render_command_reports_bad_input(tmp_path):
    ply, cams, *_ = _small_ply_and_cameras(tmp_path)
    result = _run_cli("render", "--ply", tmp_path / "missing.ply", "--cameras", cams, "--out", tmp_path / "o")
    assert result.returncode == 2 and "missing.ply" in result.stderr
    from yonosplat.commands.render import parse_background
    from yonosplat.errors import InputError

    for bad in ("red", "1,1", "0,0,2"):
        with pytest.raises(InputError, match="--background"):
            parse_background(bad)
    assert parse_background("0.5,1,0") == (0.5, 1.0, 0.0)
    (tmp_path / "broken.json").write_text('{"frames": [{"file_path": "x.png", "transform_matrix": [[2,0,0,0],[0,2,0,0],[0,0,2,0],[0,0,0,1]]}], "w": 8, "h": 8, "fl_x": 8}')
    result = _run_cli("render", "--ply", ply, "--cameras", tmp_path / "broken.json", "--out", tmp_path / "o")
    assert result.returncode == 2 and "broken.json, frame 0" in result.stderr
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_render_preview_shows_each_input_view(tmp_path):
    from PIL import Image

    from yonosplat.core import Cameras, GaussianScene
    from yonosplat.render import render_preview

    means, quats, scales, opacities, sh = random_scene(300, 1, 8, spread=0.4, size=(0.02, 0.1))
    c2w = np.stack([np.linalg.inv(look_at_viewmat(e, [0, 0, 4.0]).double().numpy()) for e in ([0, 0, 0], [1, 0, 0.5])])
    Ks = np.array([[[400.0, 0, 240.0], [0, 400.0, 160.0], [0, 0, 1]]] * 2, np.float32)
    scene = GaussianScene(means.numpy(), scales.numpy(), quats.numpy(), opacities.numpy(), sh.numpy())
    cameras = Cameras.of_size(c2w.astype(np.float32), Ks, 480, 320)
    path = render_preview(scene, cameras, tmp_path / "preview.png", tile_size=96)
    image = np.asarray(Image.open(path))
    assert image.shape == (64, 192, 3)  # two 96x64 tiles side by side (480x320 scaled to 96 wide)
    left, right = image[:, :96].astype(float), image[:, 96:].astype(float)
    assert left.mean() > 10 and right.mean() > 10
    assert np.abs(left - right).mean() > 5  # two different viewpoints


def test_huge_splats_are_sized_by_their_box_in_the_image():
    """A splat near the camera can have an alpha ellipse of billions of pixels; the depth
    slabs must be planned with its clipped box (at most W*H), or each such splat gets a
    slab (a Python iteration) of its own."""
    from yonosplat.render import splatting
    from yonosplat.render.projection import project

    means, quats, scales, opacities, _ = random_scene(200, 0, 7)
    scales[:20] = 50.0  # enormous, 4 units in front of the camera
    viewmat = look_at_viewmat([0.0, 0.0, 0.0], [0, 0, 4.0])[None]
    K = torch.tensor([[[40.0, 0, 20.0], [0, 40.0, 15.0], [0, 0, 1]]])
    proj = project(means, build_covariance(scales, quats), viewmat, K, 40, 30, 0.01, 1e10)
    footprints = splatting._Footprints.of(proj.means2d, proj.cov2d, opacities, proj.depths, proj.visible, 40, 30)
    assert float(footprints.fragments.max()) <= 40 * 30
    assert len(splatting._depth_slabs(footprints.fragments)) == 1
