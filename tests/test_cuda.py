"""Tests that need a CUDA GPU (marker `cuda`: tests/conftest.py skips them where torch sees
no GPU, so on the CI they are collected and skipped), and one that runs the gsplat
comparison's code on the CPU with the numba rasterizer in gsplat's place. tools/gpu_run.sh
runs them on a GPU machine and keeps their figures (docs/gpu_run.md):

* gsplat's CUDA rasterizer (compiled on first use) against our torch rasterizer on the same
  GPU, forward (colours, alphas, expected depths) and backward (gradients of every input);
* the full-size network (the official layout with the seeded weights of
  test_official_parity.py) on CUDA against the same network on the CPU, in fp32 and bf16.

When YONOSPLAT_CUDA_FIGURES names a file, each test appends one JSON line of its measured
differences and timings to it.
"""

from __future__ import annotations

import copy
import json
import os
import time

import pytest
import torch

from test_official_parity import seeded_model
from test_rasterizer import look_at_viewmat, random_scene
from yonosplat.render import rasterize

OUTPUTS = ("local_means", "scales", "rotations", "opacities", "sh", "c2w", "focal")


def _record(test: str, **figures) -> None:
    path = os.environ.get("YONOSPLAT_CUDA_FIGURES")
    if path:
        with open(path, "a") as handle:
            handle.write(json.dumps({"test": test, **figures}) + "\n")


def _relative(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


def _cuda_time(fn, repeats: int = 5) -> float:
    """Best wall time of fn() in milliseconds, the GPU synchronised around each call."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        torch.cuda.synchronize()
        start = time.perf_counter()
        fn()
        torch.cuda.synchronize()
        best = min(best, time.perf_counter() - start)
    return 1000 * best


# ------------------------------------------------------------------ gsplat against ours

def _gsplat_scene():
    """600 Gaussians of SH degree 3 seen by two cameras at 96x72. Opacities stay below 0.95,
    so no alpha reaches either rasterizer's cap (ours 0.99, gsplat's 0.999), the one
    documented difference between them (render/gsplat_backend.py)."""
    means, quats, scales, opacities, sh = random_scene(600, 3, 11)
    opacities = 0.05 + 0.9 * (opacities - 0.2) / 0.8
    viewmats = torch.stack([look_at_viewmat([0.3, -0.2, 0.0], [0, 0, 4.0]),
                            look_at_viewmat([1.5, 0.4, 0.5], [0, 0, 4.0])])
    Ks = torch.tensor([[[80.0, 0, 47.0], [0, 82.0, 36.5], [0, 0, 1]],
                       [[70.0, 0, 50.0], [0, 70.0, 34.0], [0, 0, 1]]])
    return (means, quats, scales, opacities, sh), viewmats, Ks, 96, 72


def _render_with_grads(backend: str, device: str, inputs, viewmats, Ks, width, height, weights):
    leaves = [t.detach().to(device).requires_grad_(True) for t in inputs]
    means, quats, scales, opacities, sh = leaves
    colors, alphas, depths = rasterize(means, quats, scales, opacities, sh, viewmats.to(device), Ks.to(device), width,
                                       height, sh_degree=3, backend=backend, render_mode="RGB+ED")
    w_rgb, w_alpha, w_depth = weights
    loss = (colors * w_rgb).sum() + (alphas * w_alpha).sum() + (depths * w_depth).sum()
    loss.backward()
    return (colors.detach(), alphas.detach(), depths.detach()), {name: leaf.grad for name, leaf in
                                                                 zip(("means", "quats", "scales", "opacities", "sh"),
                                                                     leaves)}


@pytest.mark.cuda
def test_gsplat_rasterizer_matches_ours_forward_and_backward():
    pytest.importorskip("gsplat", reason="gsplat is not installed (tools/gpu_run.sh installs its wheel from .whl/)")
    _record("gsplat_forward_backward", **_compare_with_ours("gsplat", "cuda"))


def test_numba_rasterizer_passes_the_gsplat_comparison_on_the_cpu():
    """The comparison above with the numba CPU rasterizer in gsplat's place: a second real
    implementation held to the same bounds, and the CI runs the comparison's code."""
    pytest.importorskip("numba", reason="numba is not installed")
    _compare_with_ours("numba", "cpu")


def _compare_with_ours(backend: str, device: str) -> dict:
    """Render _gsplat_scene with `backend` and with the torch rasterizer on `device`, forward
    and backward, assert that they agree and return the differences."""
    inputs, viewmats, Ks, width, height = _gsplat_scene()
    gen = torch.Generator().manual_seed(5)
    weights = tuple(torch.rand(2, height, width, c, generator=gen).to(device) for c in (3, 1, 1))
    theirs, their_grads = _render_with_grads(backend, device, inputs, viewmats, Ks, width, height, weights)
    ours, our_grads = _render_with_grads("torch", device, inputs, viewmats, Ks, width, height, weights)

    figures = {}
    for name, a, b in zip(("colors", "alphas", "depths"), ours, theirs):
        diff = (a - b).abs()
        figures[name] = {"max_abs": float(diff.max()), "mean_abs": float(diff.mean()),
                         "share_over_1e-3": float((diff > 1e-3).float().mean())}
    for name, grad in our_grads.items():
        figures[f"grad_{name}"] = {"relative": _relative(grad, their_grads[name]),
                                   "cosine": float(torch.nn.functional.cosine_similarity(
                                       grad.flatten().double(), their_grads[name].flatten().double(), dim=0))}
    assert float(ours[1].mean()) > 0.2  # the scene covers the images: the comparison means something
    for name in ("colors", "alphas"):
        # Both draw every fragment with alpha >= 1/255 and stop where transmittance would fall
        # below 1e-4; a fragment at either threshold can fall on the other side in the other
        # rasterizer's float arithmetic (gsplat uses fast-math exp), which moves that pixel by
        # at most about 1/255. Anything systematic (half-pixel shift, another dilation) moves
        # most pixels by more than 1e-3.
        assert figures[name]["mean_abs"] < 1e-4, (name, figures[name])
        assert figures[name]["share_over_1e-3"] < 0.005, (name, figures[name])
        assert figures[name]["max_abs"] < 0.02, (name, figures[name])
    covered = ours[1] > 0.5  # expected depth is alpha-normalised: compare where something is drawn
    depth_diff = (ours[2] - theirs[2]).abs()[covered]
    assert float(depth_diff.mean()) < 1e-3 * float(ours[2][covered].mean()), figures["depths"]
    for name in our_grads:
        assert figures[f"grad_{name}"]["relative"] < 1e-2 and figures[f"grad_{name}"]["cosine"] > 0.999, \
            (name, figures[f"grad_{name}"])
    return figures


@pytest.mark.cuda
def test_gsplat_and_ours_render_times():
    """Timings only (kept in the figures): forward and forward+backward of both on 20,000
    Gaussians at 224x224, two cameras. Nothing is asserted about speed; the test checks
    that both run at this size and agree."""
    pytest.importorskip("gsplat", reason="gsplat is not installed (tools/gpu_run.sh installs its wheel from .whl/)")
    means, quats, scales, opacities, sh = (t.cuda() for t in random_scene(20000, 0, 3, size=(0.01, 0.05)))
    opacities = opacities.clamp_max(0.95)
    viewmats = torch.stack([look_at_viewmat([0.3, -0.2, 0.0], [0, 0, 4.0]),
                            look_at_viewmat([1.5, 0.4, 0.5], [0, 0, 4.0])]).cuda()
    Ks = torch.tensor([[190.0, 0, 112.0], [0, 190.0, 112.0], [0, 0, 1]]).expand(2, 3, 3).cuda()
    figures, images = {}, {}
    for backend in ("gsplat", "torch"):
        def forward(backend=backend):
            return rasterize(means, quats, scales, opacities, sh, viewmats, Ks, 224, 224, sh_degree=0,
                             backend=backend)

        def forward_backward(backend=backend):
            leaf = means.clone().requires_grad_(True)
            colors = rasterize(leaf, quats, scales, opacities, sh, viewmats, Ks, 224, 224, sh_degree=0,
                               backend=backend)[0]
            colors.sum().backward()

        images[backend] = forward()[0]
        figures[backend] = {"forward_ms": _cuda_time(forward), "forward_backward_ms": _cuda_time(forward_backward)}
    _record("render_times_20000_gaussians_224", **figures)
    assert float((images["gsplat"] - images["torch"]).abs().mean()) < 1e-3


# ------------------------------------------------------------------ the network on CUDA against the CPU

@pytest.fixture(scope="module")
def network_on_cpu():
    """The official layout with the parity test's seeded weights, its inputs (two views of
    224x224 with given intrinsics) and its fp32 outputs on the CPU."""
    model = seeded_model()
    images = torch.rand(1, 2, 3, 224, 224, generator=torch.Generator().manual_seed(7))
    K = torch.tensor([[0.9, 0, 0.5], [0, 0.95, 0.5], [0, 0, 1.0]]).expand(1, 2, 3, 3)
    with torch.no_grad():
        reference = model(images, K)
    return model, images, K, reference


def _compare(reference, out) -> dict[str, float]:
    return {name: _relative(getattr(out, name), getattr(reference, name)) for name in OUTPUTS}


@pytest.mark.cuda
def test_network_fp32_on_cuda_matches_the_cpu(network_on_cpu):
    model, images, K, reference = network_on_cpu
    matmul_tf32, cudnn_tf32 = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False  # fp32 means fp32
    try:
        gpu = copy.deepcopy(model).cuda()
        with torch.no_grad():
            out = gpu(images.cuda(), K.cuda())
            ms = _cuda_time(lambda: gpu(images.cuda(), K.cuda()), repeats=3)
        errors = _compare(reference, out)
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = matmul_tf32, cudnn_tf32
    _record("network_fp32_cuda_vs_cpu", relative=errors, forward_ms_2_views_224=ms)
    # The same fp32 arithmetic summed in other orders: test_official_parity.py holds our CPU
    # network to 1e-3 of the authors' implementation; two devices running our code get the same bound.
    for name, error in errors.items():
        assert error < 1e-3, (name, errors)


@pytest.mark.cuda
def test_network_bf16_on_cuda_matches_the_cpu(network_on_cpu):
    model, images, K, reference = network_on_cpu
    gpu = copy.deepcopy(model).store_matmul_weights(torch.bfloat16).cuda()
    with torch.no_grad():
        out = gpu(images.cuda(), K.cuda())
        ms = _cuda_time(lambda: gpu(images.cuda(), K.cuda()), repeats=3)
    errors = _compare(reference, out)
    _record("network_bf16_cuda_vs_cpu_fp32", relative=errors, forward_ms_2_views_224=ms)
    # bf16 rounds every matmul input to 8 significant bits (2^-9 = 0.2%) through 60 blocks. On
    # these inputs the bf16 mode on the CPU differed from fp32 on the CPU by 0.15% (focal) to 3.1%
    # (local_means), measured 2026-12-22 (docs/gpu_run.md); other kernels round differently, so
    # the bound is about two and a half times the largest. A layer out of place (a missing
    # embedding, wrong weights) moves these outputs by tens of percent.
    for name, error in errors.items():
        assert error < 0.08, (name, errors)
