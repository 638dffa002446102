"""The compiled CPU rasterizer (backend="numba") against the PyTorch reference (backend="torch"):
the same images to 1/255 and the same gradients to 1e-4 on scenes that stress the compositing
rule, and how rasterize() picks it. numba is in tools/requirements.txt, so a missing numba
fails these tests rather than skipping them."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from test_rasterizer import look_at_viewmat, random_scene
from yonosplat.core.geometry import build_covariance
from yonosplat.errors import InputError
from yonosplat.render import rasterize

try:
    import numba
except ImportError:  # reported by test_numba_is_installed; every comparison fails too
    numba = None


def test_numba_is_installed():
    assert numba is not None, "numba is missing: pip install -r tools/requirements.txt (or pip install numba)"


def render_both(means, quats, scales, opacities, colors, viewmats, Ks, width, height, sh_degree=None, covars=None,
                backgrounds=None, seed=0, trainable=None, render_mode="RGB+ED"):
    """Images and the gradients of one fixed random loss, per backend, with respect to the
    inputs named in ``trainable`` (default: all)."""
    inputs = {"means": means, "quats": quats, "scales": scales, "covars": covars, "opacities": opacities,
              "colors": colors, "viewmats": viewmats}
    out = {}
    for backend in ("torch", "numba"):
        leaves = {k: v.clone().requires_grad_(trainable is None or k in trainable) for k, v in inputs.items()
                  if v is not None}
        images = rasterize(leaves["means"], leaves.get("quats"), leaves.get("scales"), leaves["opacities"],
                           leaves["colors"], leaves["viewmats"], Ks, width, height, sh_degree=sh_degree,
                           covars=leaves.get("covars"), backgrounds=backgrounds, backend=backend,
                           render_mode=render_mode)
        gen = torch.Generator().manual_seed(seed)
        loss = sum((image * torch.rand(image.shape, generator=gen)).sum() for image in images if image is not None)
        loss.backward()
        out[backend] = ([None if image is None else image.detach() for image in images],
                        {k: v.grad for k, v in leaves.items() if v.requires_grad})
    return out


def assert_same(out, min_coverage=0.3):
    (colours, alphas, depths), grads = out["numba"]
    (ref_colours, ref_alphas, ref_depths), ref_grads = out["torch"]
    assert float(ref_alphas.mean()) > min_coverage  # the scene really covers the images
    assert float((colours - ref_colours).abs().max()) <= 1 / 255
    assert float((alphas - ref_alphas).abs().max()) <= 1 / 255
    assert (depths is None) == (ref_depths is None)
    if depths is not None:
        drawn = ref_alphas > 0.05
        assert float(((depths - ref_depths).abs() / ref_depths.abs().clamp_min(1e-6))[drawn].max()) <= 1e-3
    for name, ref in ref_grads.items():
        grad = grads[name]
        scale = float(ref.abs().max())
        assert scale > 0, f"{name}: no gradient at all"
        relative = float((grad - ref).norm() / ref.norm())
        assert relative <= 1e-4, f"{name}: ||numba - torch|| / ||torch|| = {relative:.2e}"
        np.testing.assert_allclose(grad.numpy(), ref.numpy(), rtol=1e-3, atol=1e-4 * scale, err_msg=name)


def cameras(eyes, target=(0.0, 0.0, 4.0), focal=60.0, width=70, height=50):
    viewmats = torch.stack([look_at_viewmat(eye, list(target)) for eye in eyes])
    K = torch.tensor([[focal, 0, width / 2 - 3.0], [0, focal, height / 2 + 2.0], [0, 0, 1]])
    return viewmats, K.expand(len(eyes), 3, 3).clone(), width, height


@pytest.mark.parametrize("sh_degree", [0, 3])
def test_random_gaussians_several_cameras_and_a_background(sh_degree):
    means, quats, scales, opacities, sh = random_scene(400, sh_degree, seed=1 + sh_degree)
    viewmats, Ks, width, height = cameras([[0.3, -0.2, 0.0], [1.5, 0.5, 1.0], [-1.0, 0.2, 0.5]])
    backgrounds = torch.tensor([[0.1, 0.2, 0.3], [1.0, 1.0, 1.0], [0.0, 0.5, 0.0]])
    assert_same(render_both(means, quats, scales, opacities, sh, viewmats, Ks, width, height, sh_degree=sh_degree,
                            backgrounds=backgrounds))


def test_dense_faint_overlapping_splats_like_a_reconstruction():
    """Thousands of faint, pixel-sized to mid-sized splats: hundreds per pixel, as a feedforward
    reconstruction makes them, so that long per-pixel lists and the 1/255 skip both matter."""
    gen = torch.Generator().manual_seed(7)
    n = 6000
    z = 3 + 2 * torch.rand(n, generator=gen)
    means = torch.cat([(torch.rand(n, 2, generator=gen) - 0.5) * z[:, None] * 1.3, z[:, None]], 1)
    scales = z[:, None] / 60 * torch.exp(0.8 * torch.randn(n, 3, generator=gen)) * 2
    quats = torch.randn(n, 4, generator=gen)
    opacities = 0.01 + 0.2 * torch.rand(n, generator=gen)
    sh = 0.5 * torch.randn(n, 1, 3, generator=gen)
    viewmats, Ks, width, height = cameras([[0.0, 0.0, 0.0], [0.3, 0.2, -0.2]], target=(0.0, 0.0, 4.0), width=64,
                                          height=48)
    out = render_both(means, quats, scales, opacities, sh, viewmats, Ks, width, height, sh_degree=0)
    assert_same(out)
    assert float(out["torch"][0][1].min()) < 0.999  # faint: most pixels are not opaque


@pytest.mark.parametrize("render_mode", ["RGB+ED", "RGB"])
@pytest.mark.parametrize("trainable", [("viewmats",), ("means", "colors", "viewmats")])
def test_only_the_gradients_asked_for_as_in_alignment_and_post_optimisation(trainable, render_mode):
    """Pose alignment wants the cameras' gradient alone, post-optimisation means, colours and
    cameras: the compiled passes skip the rest, and what they do give must still match. Both
    render colours only ("RGB"), where SH degree 0 hands the compositor one colour per
    Gaussian shared by the cameras (a stride-0 view)."""
    means, quats, scales, opacities, sh = random_scene(400, 0, seed=7)
    viewmats, Ks, width, height = cameras([[0.3, -0.2, 0.0], [1.5, 0.5, 1.0]])
    out = render_both(means, quats, scales, opacities, sh, viewmats, Ks, width, height, sh_degree=0,
                      trainable=trainable, render_mode=render_mode)
    assert set(out["numba"][1]) == set(out["torch"][1]) == set(trainable)
    assert_same(out)


def test_tile_lists_too_long_for_float32_counts_go_to_the_pytorch_compositor(monkeypatch):
    """Forward counts a tile's list entries in float32 (exact below 2^24): a render with a
    longer list must composite in PyTorch instead, with the reference's result."""
    from yonosplat.render import numba_kernels, numba_rasterizer

    means, quats, scales, opacities, sh = random_scene(300, 0, seed=4)
    viewmats, Ks, width, height = cameras([[0.3, -0.2, 0.0]])
    args = (means, quats, scales, opacities, sh, viewmats, Ks, width, height)
    reference = rasterize(*args, sh_degree=0, backend="torch")
    monkeypatch.setattr(numba_kernels, "MAX_TILE_LIST", 8)  # lists here are longer

    def refuse(*_):
        raise AssertionError("the compiled compositor ran on a list it cannot count")

    monkeypatch.setattr(numba_rasterizer._NumbaComposite, "apply", refuse)
    for got, want in zip(rasterize(*args, sh_degree=0, backend="numba"), reference):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_opaque_stacks_stop_by_the_transmittance_rule():
    """Many opaque layers: most pixels stop at T < 1e-4, many Gaussians reach the 0.99 cap."""
    means, quats, scales, opacities, sh = random_scene(1500, 1, seed=4, spread=0.6, size=(0.05, 0.3))
    opacities = 0.7 + 0.3 * torch.rand(1500, generator=torch.Generator().manual_seed(5))
    opacities[:200] = 1.0
    viewmats, Ks, width, height = cameras([[0.0, 0.0, 0.0], [0.5, -0.5, 0.5]])
    out = render_both(means, quats, scales, opacities, sh, viewmats, Ks, width, height, sh_degree=1)
    assert_same(out)
    assert float((out["torch"][0][1] > 1 - 1e-3).float().mean()) > 0.5


def test_off_screen_behind_huge_tiny_and_transparent_gaussians_with_covariances():
    means, quats, scales, opacities, sh = random_scene(300, 2, seed=9)
    means[:30, 2] = -means[:30, 2]  # behind the camera
    means[30:60, :2] *= 6.0  # mostly off screen, some partly on it
    scales[60:65] = 3.0  # huge: each covers the whole image
    opacities[60:65] = 0.3
    scales[65:100] = 1e-4  # tiny: only the 0.3 px^2 dilation is left
    opacities[100:130] = 0.0  # invisible
    opacities[130:140] = 1.0 / 255  # just at the threshold
    scales[140:160, 0] *= 30.0  # long needles
    covars = build_covariance(scales, quats)
    viewmats, Ks, width, height = cameras([[0.0, 0.0, 0.0], [0.2, 0.1, 3.5], [2.0, 0.0, 2.0]])
    out = render_both(means, None, None, opacities, sh, viewmats, Ks, width, height, sh_degree=2, covars=covars,
                      backgrounds=torch.tensor([[0.3, 0.3, 0.3]]).expand(3, 3))
    assert_same(out)


def test_per_camera_colours_with_any_channel_count():
    means, quats, scales, opacities, _ = random_scene(200, 0, seed=11)
    colors = torch.rand(2, 200, 1, generator=torch.Generator().manual_seed(12))
    viewmats, Ks, width, height = cameras([[0.0, 0.0, 0.0], [0.4, 0.0, 0.2]], width=33, height=17)
    assert_same(render_both(means, quats, scales, opacities, colors, viewmats, Ks, width, height))


def test_empty_and_invisible_scenes():
    K = torch.tensor([[[10.0, 0, 5.0], [0, 10.0, 5.0], [0, 0, 1]]])
    colour, alpha, _ = rasterize(torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0),
                                 torch.zeros(0, 3), torch.eye(4)[None], K, 10, 10, backend="numba")
    assert colour.shape == (1, 10, 10, 3) and float(alpha.abs().max()) == 0
    means = torch.tensor([[0.0, 0.0, -1.0]], requires_grad=True)
    colour, _, _ = rasterize(means, torch.tensor([[1.0, 0, 0, 0]]), torch.ones(1, 3), torch.ones(1), torch.ones(1, 3),
                             torch.eye(4)[None], K, 10, 10, backend="numba")
    colour.sum().backward()
    assert torch.equal(means.grad, torch.zeros(1, 3))


def test_the_compiled_projection_matches_autograd_through_project():
    """numba_projection against projection.project on its own: every output, and the gradients
    of a random loss on means2d, conics and depths at means, covariances and viewmats (Gaussians
    on screen, beyond the Jacobian's clamp, behind the camera and past the far plane)."""
    from yonosplat.render.numba_rasterizer import project_numba
    from yonosplat.render.projection import project

    means, quats, scales, _, _ = random_scene(500, 0, seed=21)
    means[:40, :2] *= 8.0  # far off screen: the Jacobian is clamped
    means[40:60, 2] = -means[40:60, 2]  # behind the camera
    means[60:70, 2] = 50.0  # beyond the far plane
    covars = build_covariance(scales, quats)
    viewmats, Ks, width, height = cameras([[0.0, 0.0, 0.0], [0.7, -0.3, 0.4], [-1.0, 0.5, 1.5]])
    gen = torch.Generator().manual_seed(3)
    weights = [torch.randn(3, 500, 2, generator=gen), torch.randn(3, 500, 3, generator=gen),
               torch.randn(3, 500, generator=gen)]
    results = {}
    for name, projector in (("torch", project), ("numba", project_numba)):
        leaves = [t.clone().requires_grad_(True) for t in (means, covars, viewmats)]
        proj = projector(*leaves, Ks, width, height, 0.01, 20.0)
        seen = proj.visible[..., None]
        loss = sum((torch.where(seen, out, 0) * w).sum() for out, w in
                   zip((proj.means2d, proj.conics, proj.depths[..., None]), (weights[0], weights[1], weights[2][..., None])))
        loss.backward()
        results[name] = (proj, [leaf.grad for leaf in leaves])
    (ref, ref_grads), (got, grads) = results["torch"], results["numba"]
    assert torch.equal(got.visible, ref.visible) and 0 < int(ref.visible.sum()) < ref.visible.numel()
    for field in ("means2d", "conics", "depths", "cov2d", "cam_centres"):
        a, b = getattr(got, field), getattr(ref, field)
        mask = ref.visible if field not in ("cam_centres", "depths") else torch.ones_like(b, dtype=torch.bool)
        if mask.dim() < b.dim():
            mask = mask[..., None].expand_as(b)
        torch.testing.assert_close(a[mask], b[mask], rtol=1e-5, atol=1e-5, msg=field)
    for name, grad, ref_grad in zip(("means", "covars", "viewmats"), grads, ref_grads):
        relative = float((grad - ref_grad).norm() / ref_grad.norm())
        assert relative <= 1e-5, f"{name}: ||numba - torch|| / ||torch|| = {relative:.2e}"


def test_intrinsics_that_need_a_gradient_get_it_from_the_pytorch_projection():
    means, quats, scales, opacities, sh = random_scene(300, 0, seed=5)
    viewmats, Ks, width, height = cameras([[0.0, 0.0, 0.0], [0.3, 0.1, 0.2]])
    grads = {}
    for backend in ("torch", "numba"):
        K = Ks.clone().requires_grad_(True)
        colour = rasterize(means, quats, scales, opacities, sh, viewmats, K, width, height, sh_degree=0,
                           backend=backend)[0]
        (colour * torch.linspace(0, 1, colour.numel()).reshape(colour.shape)).sum().backward()
        grads[backend] = K.grad
    assert float(grads["torch"].abs().max()) > 0
    torch.testing.assert_close(grads["numba"], grads["torch"], rtol=1e-3, atol=1e-4 * float(grads["torch"].abs().max()))


def test_auto_uses_numba_for_float32_cpu_tensors_and_torch_otherwise(monkeypatch):
    from yonosplat.render import numba_rasterizer, torch_rasterizer

    used = []
    for module, name in ((numba_rasterizer, "rasterize_numba"), (torch_rasterizer, "rasterize_torch")):
        real = getattr(module, name)
        monkeypatch.setattr(module, name, lambda *a, real=real, name=name: used.append(name) or real(*a))
    scene = random_scene(20, 1, seed=0)
    K = torch.tensor([[[20.0, 0, 8.0], [0, 20.0, 8.0], [0, 0, 1]]])
    rasterize(*scene, torch.eye(4)[None], K, 16, 16, sh_degree=1)
    rasterize(*(t.double() for t in scene), torch.eye(4, dtype=torch.float64)[None], K.double(), 16, 16, sh_degree=1)
    assert used == ["rasterize_numba", "rasterize_torch"]
    with pytest.raises(InputError, match="float32 CPU tensors"):
        rasterize(*(t.double() for t in scene), torch.eye(4, dtype=torch.float64)[None], K.double(), 16, 16,
                  sh_degree=1, backend="numba")
    with pytest.raises(InputError, match="'numba'"):
        rasterize(*scene, torch.eye(4)[None], K, 16, 16, sh_degree=1, backend="cuda")
    # numba runs on as many threads as torch.
    assert numba.get_num_threads() == min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)


def _run_python(code: str, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, **env))


TINY_RENDER = """
import torch
from yonosplat.render import rasterize
K = torch.tensor([[[20.0, 0, 8.0], [0, 20.0, 8.0], [0, 0, 1]]])
args = (torch.tensor([[0.0, 0.0, 2.0]]), torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), 0.1), torch.full((1,), 0.5),
        torch.ones(1, 3), torch.eye(4)[None], K, 16, 16)
colour, _, _ = rasterize(*args, backend="auto")
print(float(colour.max()) > 0.1)
"""


def test_a_broken_numba_leaves_the_torch_path_working():
    code = """
import sys
class NoNumba:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "numba":
            raise ImportError("numba is broken here")
sys.meta_path.insert(0, NoNumba())
""" + TINY_RENDER + """
from yonosplat.errors import InputError
try:
    rasterize(*args, backend="numba")
except InputError as error:
    print("InputError", error)
"""
    result = _run_python(code)
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines()[0] == "True" and "InputError" in result.stdout


def test_the_kernels_exponential_is_accurate_over_its_whole_range():
    """The compositing kernels' own float32 exp(-q / 2), on a grid of step 2^-16 over
    q in [0, 20] and beyond both clamps: within 3e-7 of exp in float64, and never above 1."""
    from yonosplat.render import numba_kernels

    @numba.njit
    def evaluate(values):
        out = np.empty_like(values)
        for i in range(values.shape[0]):
            out[i] = numba_kernels._exp_half(values[i])
        return out

    q = np.arange(0, 20 * 65536 + 1, dtype=np.float32) / np.float32(65536)
    got = evaluate(q)
    assert np.abs(got / np.exp(-0.5 * q.astype(np.float64)) - 1).max() < 3e-7
    assert got.max() <= 1.0
    clamped = evaluate(np.array([60.0, -1.0], np.float32))  # clamped to [0, 20]
    np.testing.assert_allclose(clamped, [np.exp(-10.0), 1.0], rtol=3e-7)


def test_an_unusable_cache_folder_is_not_fatal(tmp_path):
    # NUMBA_CACHE_DIR below a regular file can be neither created nor written, even by root.
    (tmp_path / "file").write_text("")
    result = _run_python(TINY_RENDER, NUMBA_CACHE_DIR=str(tmp_path / "file" / "cache"))
    assert result.returncode == 0 and result.stdout.strip() == "True", result.stderr


def test_kernels_compile_without_any_cache_location(monkeypatch):
    """Where no folder at all can hold numba's cache, decorating falls back to no cache."""
    from numba.core import caching

    from yonosplat.render import numba_kernels

    monkeypatch.setattr(caching.CacheImpl, "_locator_classes", [])
    with pytest.raises(RuntimeError, match="no locator"):
        numba.njit(cache=True)(_double)
    assert numba_kernels._jit()(_double)(21) == 42


def _double(x):
    return 2 * x


def test_the_prefetch_hint_takes_integer_indices_only():
    """`_prefetch` (llvm.prefetch) compiles for integer indices, one per dimension or fewer, and
    changes nothing; a float index, the int64 + uint64 slip numba turns into float64, is a
    typing error rather than a silently truncated address."""
    from yonosplat.render.numba_kernels import _prefetch

    @numba.njit
    def read_after_hint(table, row):
        _prefetch(table, (row, 1))
        _prefetch(table, row)
        return table[row, 1]

    table = np.arange(12.0).reshape(4, 3)
    assert read_after_hint(table, 2) == 7.0 and table[2, 1] == 7.0

    @numba.njit
    def hint(values, where):
        _prefetch(values, where)

    hint(np.zeros(3), 1)
    with pytest.raises(numba.core.errors.TypingError):
        hint(np.zeros(3), 1.5)
    with pytest.raises(numba.core.errors.TypingError):
        hint(np.zeros(3), (1, 0))  # two indices into a 1-D array
