"""Adapter to gsplat's CUDA rasterizer (https://docs.gsplat.studio, `gsplat.rasterization`).

Only imported when CUDA is available and the caller did not ask for the torch backend,
so CPU runs never import gsplat or trigger its JIT compilation.

Its CUDA kernels are not exercised by the CPU test suite; tests/test_gsplat_reference.py
checks that the torch backend projects and colours exactly like gsplat's PyTorch reference
code. Known difference from the torch backend: gsplat caps alpha at 0.999 where the torch
backend (like the original 3DGS rasterizer used by YoNoSplat) caps at 0.99, so nearly
opaque splats differ slightly.
"""

from __future__ import annotations

import importlib.util

from torch import Tensor


def gsplat_available() -> bool:
    return importlib.util.find_spec("gsplat") is not None


def rasterize_gsplat(means: Tensor, quats: Tensor | None, scales: Tensor | None, covars: Tensor | None,
                     opacities: Tensor, colors: Tensor, viewmats: Tensor, Ks: Tensor, width: int, height: int,
                     sh_degree: int | None, backgrounds: Tensor | None, near_plane: float,
                     far_plane: float, render_mode: str = "RGB+ED") -> tuple[Tensor, Tensor, Tensor | None]:
    import gsplat  # deferred: compiles CUDA kernels on first use

    if covars is not None:
        quats = scales = None  # gsplat takes either a covariance or quaternion + scale
    render, alphas, _meta = gsplat.rasterization(
        means=means,
        quats=quats,
        scales=scales,
        covars=covars,
        opacities=opacities,
        colors=colors,
        viewmats=viewmats,
        Ks=Ks,
        width=width,
        height=height,
        near_plane=near_plane,
        far_plane=far_plane,
        eps2d=0.3,
        sh_degree=sh_degree,
        packed=False,
        backgrounds=backgrounds,
        render_mode=render_mode,
        rasterize_mode="classic",
    )
    if render_mode == "RGB":
        return render, alphas, None
    return render[..., :-1], alphas, render[..., -1:]
