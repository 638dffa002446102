"""The torch rasterizer's conventions against gsplat's own PyTorch reference code.

gsplat (the CUDA backend used on GPUs) ships pure-PyTorch reference implementations of its
kernels in `gsplat.cuda._torch_impl`; its projection, SH evaluation and covariance
construction run on a CPU without compiling anything. Agreement here means the CPU
backend projects Gaussians exactly as the GPU backend does (same EWA Jacobian clamping,
0.3 px^2 dilation, conic layout, depth) and colours them with the same SH basis. The
compositing itself is checked against a brute-force 3DGS renderer in test_rasterizer.py.
"""

from __future__ import annotations

import torch

from gsplat.cuda import _torch_impl as gsplat_ref
from test_rasterizer import look_at_viewmat, random_scene
from yonosplat.core.geometry import build_covariance
from yonosplat.render.projection import DILATION_PX2, project
from yonosplat.core.sh import evaluate_sh


def _cameras():
    viewmats = torch.stack([look_at_viewmat([0.3, -0.2, 0.0], [0, 0, 4.0], torch.float64),
                            look_at_viewmat([2.5, 0.5, 1.0], [0, 0, 4.0], torch.float64)])
    Ks = torch.tensor([[[60.0, 0, 31.0], [0, 64.0, 22.5], [0, 0, 1]],
                       [[45.0, 0, 40.0], [0, 45.0, 20.0], [0, 0, 1]]], dtype=torch.float64)
    return viewmats, Ks


def test_covariances_match_gsplat():
    _, quats, scales, _, _ = random_scene(200, 0, 0, dtype=torch.float64)
    ours = build_covariance(scales, quats)
    theirs, _ = gsplat_ref._quat_scale_to_covar_preci(quats, scales, compute_covar=True, compute_preci=False)
    torch.testing.assert_close(ours, theirs, rtol=1e-10, atol=1e-12)


def test_projection_matches_gsplat():
    # Spread wide so that some Gaussians sit far outside the view, where the Jacobian is clamped.
    means, quats, scales, _, _ = random_scene(400, 0, 1, dtype=torch.float64, spread=3.0)
    covars = build_covariance(scales, quats)
    viewmats, Ks = _cameras()
    width, height = 64, 48
    ours = project(means, covars, viewmats, Ks, width, height, near_plane=0.01, far_plane=1e10)
    radii, means2d, depths, conics, _ = gsplat_ref._fully_fused_projection(
        means, covars, viewmats, Ks, width, height, eps2d=DILATION_PX2, near_plane=0.01, far_plane=1e10)
    in_front = ours.visible & (radii > 0).all(-1)  # gsplat also drops Gaussians off screen
    assert int(in_front.sum()) > 200 and bool((~in_front).any())
    torch.testing.assert_close(ours.depths, depths, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(ours.means2d[in_front], means2d[in_front], rtol=1e-10, atol=1e-9)
    torch.testing.assert_close(ours.conics[in_front], conics[in_front], rtol=1e-8, atol=1e-10)
    # Everything gsplat keeps, we keep (we cull off-screen Gaussians later, per pixel row).
    assert bool(ours.visible[(radii > 0).all(-1)].all())


def test_sh_colours_match_gsplat():
    for degree in range(4):
        means, _, _, _, sh = random_scene(300, degree, 2 + degree, dtype=torch.float64)
        viewmats, _ = _cameras()
        centres = torch.linalg.inv(viewmats)[:, :3, 3]
        dirs = means[None] - centres[:, None]
        ours = evaluate_sh(sh[None], dirs, degree)
        # gsplat's rasterization() adds 0.5 and clamps at 0 after _spherical_harmonics.
        theirs = (gsplat_ref._spherical_harmonics(degree, dirs, sh[None].expand(2, -1, -1, -1)) + 0.5).clamp_min(0)
        torch.testing.assert_close(ours, theirs, rtol=1e-10, atol=1e-10)
