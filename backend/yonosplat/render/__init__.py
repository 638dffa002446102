"""Differentiable Gaussian rendering.

* `render(scene, cameras)`: a `GaussianScene` seen by `Cameras` -- what every caller uses.
* `rasterize(...)`: the tensor-level API beneath it, with gsplat's conventions (pure
  PyTorch anywhere, compiled Numba compositing on CPU when numba is installed, gsplat on
  CUDA when installed). A new backend goes behind it.
* `render_preview`: preview.png of a reconstruction seen from its input cameras.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from ..core import Cameras, GaussianScene
from ..core.geometry import build_covariance
from ..core.sh import num_sh_coeffs
from ..errors import InputError

__all__ = ["Rendering", "rasterize", "render", "render_preview"]


RENDER_MODES = ("RGB+ED", "RGB")  # gsplat's names: colours with expected depth, colours alone


class Rendering(NamedTuple):
    colors: Tensor  # (C, H, W, 3)
    alphas: Tensor  # (C, H, W, 1)
    depths: Tensor | None  # (C, H, W, 1) alpha-normalised camera z, 0 where nothing was drawn; None in "RGB" mode


def render(scene: GaussianScene, cameras: Cameras, background=None, near_plane: float = 0.01,
           far_plane: float = 1e10, backend: str = "auto", device=None, render_mode: str = "RGB+ED",
           covars: Tensor | None = None) -> Rendering:
    """Render ``scene`` from every camera; differentiable in the scene's and cameras' tensors.

    The cameras must share one image size (``cameras.resized(w, h)`` gives them one).
    numpy inputs become float32 tensors on ``device`` (default: the scene's device, else
    the CPU). ``background``: an RGB colour in [0, 1], or (C, 3) colours; None is black.
    ``render_mode="RGB"`` skips the depth map (depths is None): a loss on colours alone,
    such as refinement's, saves its compositing that way. ``covars`` (N, 3, 3): the 3D
    covariances to draw instead of those of the scene's scales and rotations, for a caller
    that renders the same shapes many times (refinement computes them once).
    """
    if len(cameras) == 0:
        raise ValueError("render: no cameras")
    width, height = (int(v) for v in cameras.sizes[0])
    if not (cameras.widths == width).all() or not (cameras.heights == height).all():
        raise ValueError("render: the cameras have different image sizes; render them one at a time or "
                         "resize them with cameras.resized(width, height)")
    if device is None:
        device = scene.means.device if isinstance(scene.means, Tensor) else torch.device("cpu")
    scene, cameras = scene.to_torch(device), cameras.to_torch(device)  # no copies when already there
    backgrounds = None
    if background is not None:
        backgrounds = torch.as_tensor(background, dtype=torch.float32, device=device).reshape(-1, 3)
        backgrounds = backgrounds.expand(len(cameras), 3)
    quats, scales = (scene.rotations, scene.scales) if covars is None else (None, None)
    return Rendering(*rasterize(scene.means, quats, scales, scene.opacities, scene.sh,
                                cameras.w2c(), cameras.K, width, height, sh_degree=scene.sh_degree, covars=covars,
                                backgrounds=backgrounds, near_plane=near_plane, far_plane=far_plane,
                                backend=backend, render_mode=render_mode))


def rasterize(means: Tensor, quats: Tensor | None, scales: Tensor | None, opacities: Tensor, colors: Tensor,
              viewmats: Tensor, Ks: Tensor, width: int, height: int, sh_degree: int | None = None,
              covars: Tensor | None = None, backgrounds: Tensor | None = None, near_plane: float = 0.01,
              far_plane: float = 1e10, backend: str = "auto",
              render_mode: str = "RGB+ED") -> tuple[Tensor, Tensor, Tensor | None]:
    """Render N Gaussians into C cameras, with gsplat's conventions.

    means (N,3); either quats (N,4) wxyz + scales (N,3) standard deviations, or covars
    (N,3,3); opacities (N,) in [0,1]; colors (N,D) or (C,N,D) values when sh_degree is
    None, else SH coefficients (N,K,3) with K >= (sh_degree+1)^2; viewmats (C,4,4)
    world-to-camera in OpenCV axes; Ks (C,3,3) in pixels; backgrounds (C,D).
    backend: "auto" (gsplat on CUDA when installed; numba for float32 CPU tensors when
    numba is installed; else torch), "torch", "numba" or "gsplat".

    Returns colours (C,H,W,D), alphas (C,H,W,1) and expected depths (C,H,W,1)
    (alpha-normalised camera z; 0 where nothing was drawn), or None for the depths when
    render_mode is "RGB" (gsplat's modes; "RGB+ED", the default, renders both).
    """
    _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height, sh_degree, covars,
                  backgrounds)
    if render_mode not in RENDER_MODES:
        raise InputError(f"rasterize: render_mode must be one of {', '.join(map(repr, RENDER_MODES))}, "
                         f"got {render_mode!r}")
    if backend not in ("auto", "torch", "numba", "gsplat"):
        raise InputError(f"rasterize: backend must be 'auto', 'torch', 'numba' or 'gsplat', got {backend!r}")
    if backend == "gsplat" and not (means.is_cuda and _available("gsplat")):
        raise InputError("rasterize: backend 'gsplat' needs CUDA tensors and the gsplat package "
                         "(pip install gsplat); use backend='torch' or 'auto' otherwise")
    numba_fits = means.device.type == "cpu" and _all_float32(means, quats, scales, covars, opacities, colors,
                                                             viewmats, Ks, backgrounds)
    if backend == "numba" and not (numba_fits and _available("numba")):
        raise InputError("rasterize: backend 'numba' needs float32 CPU tensors and the numba package "
                         "(pip install numba); use backend='torch' or 'auto' otherwise")
    # Checking is_cuda first means a CPU call never looks for (let alone imports) gsplat.
    use_gsplat = backend == "gsplat" or (backend == "auto" and means.is_cuda and _available("gsplat"))
    if use_gsplat:
        from .gsplat_backend import rasterize_gsplat

        return rasterize_gsplat(means, quats, scales, covars, opacities, colors, viewmats, Ks, width, height,
                                sh_degree, backgrounds, near_plane, far_plane, render_mode)
    if covars is None:
        covars = build_covariance(scales, quats)
    if backend == "numba" or (backend == "auto" and numba_fits and _available("numba")):
        from .numba_rasterizer import rasterize_numba as rasterize_cpu
    else:
        from .torch_rasterizer import rasterize_torch as rasterize_cpu
    return rasterize_cpu(means, covars, opacities, colors, viewmats, Ks, int(width), int(height), sh_degree,
                         backgrounds, near_plane, far_plane, render_mode)


def _all_float32(*tensors: Tensor | None) -> bool:
    return all(t is None or t.dtype == torch.float32 for t in tensors)


def _available(backend: str) -> bool:
    """Whether the optional package behind ``backend`` ("gsplat" or "numba") is installed; the
    backend's module is imported only when this is asked."""
    if backend == "gsplat":
        from .gsplat_backend import gsplat_available

        return gsplat_available()
    from .numba_rasterizer import numba_available

    return numba_available()


def _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height, sh_degree, covars,
                  backgrounds) -> None:
    """Shape checks with messages that say which argument is wrong and what is expected."""
    def fail(msg: str):
        raise ValueError(f"rasterize: {msg}")

    if means.dim() != 2 or means.shape[-1] != 3:
        fail(f"means must be (N, 3), got {tuple(means.shape)}")
    n = means.shape[0]
    if covars is None:
        if quats is None or scales is None:
            fail("pass either covars (N, 3, 3) or both quats (N, 4) and scales (N, 3)")
        if tuple(quats.shape) != (n, 4):
            fail(f"quats must be ({n}, 4) wxyz, got {tuple(quats.shape)}")
        if tuple(scales.shape) != (n, 3):
            fail(f"scales must be ({n}, 3), got {tuple(scales.shape)}")
    elif tuple(covars.shape) != (n, 3, 3):
        fail(f"covars must be ({n}, 3, 3), got {tuple(covars.shape)}")
    if tuple(opacities.shape) != (n,):
        fail(f"opacities must be ({n},), got {tuple(opacities.shape)}")
    if viewmats.dim() != 3 or viewmats.shape[-2:] != (4, 4):
        fail(f"viewmats must be (C, 4, 4) world-to-camera matrices, got {tuple(viewmats.shape)}")
    c = viewmats.shape[0]
    if tuple(Ks.shape) != (c, 3, 3):
        fail(f"Ks must be ({c}, 3, 3) pixel intrinsics, got {tuple(Ks.shape)}")
    if int(width) <= 0 or int(height) <= 0:
        fail(f"width and height must be positive, got {width}x{height}")
    if sh_degree is None:
        if not (colors.dim() == 2 and colors.shape[0] == n) and not (colors.dim() == 3 and colors.shape[:2] == (c, n)):
            fail(f"colors must be ({n}, D) or ({c}, {n}, D) when sh_degree is None, got {tuple(colors.shape)}")
    else:
        if not 0 <= int(sh_degree) <= 3:
            fail(f"sh_degree must be 0..3 or None, got {sh_degree}")
        need = num_sh_coeffs(int(sh_degree))
        if colors.dim() != 3 or colors.shape[0] != n or colors.shape[1] < need or colors.shape[2] != 3:
            fail(f"colors must be SH coefficients ({n}, >={need}, 3) for sh_degree {sh_degree}, "
                 f"got {tuple(colors.shape)}")
    if backgrounds is not None and tuple(backgrounds.shape) != (c, colors.shape[-1]):
        fail(f"backgrounds must be ({c}, {colors.shape[-1]}), got {tuple(backgrounds.shape)}")


def __getattr__(name: str):
    """`render_preview` comes from preview.py on first use (it loads Pillow)."""
    if name == "render_preview":
        from .preview import render_preview

        return render_preview
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
