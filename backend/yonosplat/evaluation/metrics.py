"""Image metrics with the definitions used by pixelSplat, NoPoSplat and YoNoSplat.

Images are torch tensors (B, 3, H, W) with values in [0, 1]; both metrics are batched so
that they run wherever the tensors live (CPU or GPU).

* PSNR: both images clipped to [0, 1], MSE over all pixels and channels of each image.
* SSIM: the value scikit-image's ``structural_similarity(a, b, win_size=11,
  gaussian_weights=True, sigma=1.5, data_range=1.0, channel_axis=0)`` returns -- the
  call those papers make. That keeps skimage's defaults, in particular the sample
  covariance correction N/(N-1) with N = 11*11, and skimage ignores a 5-pixel border
  (the filter radius), so a 'valid' convolution gives exactly the pixels it averages.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..errors import InputError

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_K1 = 0.01
SSIM_K2 = 0.03
# psnr() caps at this value for identical images instead of returning infinity (JSON has no inf).
PSNR_MAX_DB = 100.0


def _check_pair(a: Tensor, b: Tensor, what: str) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{what}: rendered and ground-truth images differ in shape, {tuple(a.shape)} vs {tuple(b.shape)}")
    if a.ndim != 4 or a.shape[1] != 3:
        raise ValueError(f"{what}: expected images shaped (B, 3, H, W), got {tuple(a.shape)}")


def psnr(prediction: Tensor, target: Tensor) -> Tensor:
    """Peak signal-to-noise ratio in dB, one value per image: (B,)."""
    _check_pair(prediction, target, "psnr")
    pred = prediction.clamp(0, 1).double()
    ref = target.clamp(0, 1).double()
    mse = (pred - ref).pow(2).flatten(1).mean(dim=1)
    return (-10 * torch.log10(mse.clamp_min(10 ** (-PSNR_MAX_DB / 10)))).to(prediction.dtype)


def _gaussian_taps(device: torch.device, dtype: torch.dtype) -> Tensor:
    """The 11 normalised taps scipy.ndimage uses for sigma 1.5 (radius int(3.5 * 1.5 + 0.5) = 5)."""
    radius = SSIM_WINDOW // 2
    x = torch.arange(-radius, radius + 1, device=device, dtype=dtype)
    taps = torch.exp(-0.5 * (x / SSIM_SIGMA) ** 2)
    return taps / taps.sum()


def _band_matrix(size: int, taps: Tensor) -> Tensor:
    """(size, size - 10) matrix whose column j holds the taps at rows j .. j + 10: multiplying by
    it filters along an axis, keeping only the outputs whose whole window lies inside."""
    out = size - len(taps) + 1
    band = taps.new_zeros(size, out)
    cols = torch.arange(out, device=taps.device)
    rows = cols[:, None] + torch.arange(len(taps), device=taps.device)[None]
    band[rows, cols[:, None].expand_as(rows)] = taps.expand(out, -1)
    return band


def _blur_valid(images: Tensor, taps: Tensor) -> Tensor:
    """Separable Gaussian filter of (B, C, H, W) images over the 'valid' region.

    Two matrix products with banded matrices: on CPUs this is several times faster than
    a depthwise convolution, and it is exact (the same sums)."""
    height, width = images.shape[-2:]
    along_rows = images @ _band_matrix(width, taps)
    return (along_rows.transpose(-1, -2) @ _band_matrix(height, taps)).transpose(-1, -2)


def ssim(prediction: Tensor, target: Tensor) -> Tensor:
    """Structural similarity, one value per image (B,), averaged over the three channels."""
    _check_pair(prediction, target, "ssim")
    height, width = prediction.shape[-2:]
    if min(height, width) < SSIM_WINDOW:
        raise InputError(f"ssim: images of {width}x{height} pixels are smaller than its {SSIM_WINDOW}-pixel window; "
                         f"evaluate at {SSIM_WINDOW}x{SSIM_WINDOW} pixels or more")
    # float32 keeps within 1e-5 of skimage's float64 for images in [0, 1]; float64 stays float64.
    work = torch.float64 if prediction.dtype == torch.float64 else torch.float32
    x = prediction.to(work)
    y = target.to(work)
    taps = _gaussian_taps(x.device, work)
    n = SSIM_WINDOW * SSIM_WINDOW
    cov_norm = n / (n - 1)

    # All five local moments in one filtering pass: (B, 15, H', W') -> five (B, 3, H', W').
    moments = _blur_valid(torch.cat([x, y, x * x, y * y, x * y], dim=1), taps)
    mu_x, mu_y, xx, yy, xy = moments.chunk(5, dim=1)
    var_x = cov_norm * (xx - mu_x * mu_x)
    var_y = cov_norm * (yy - mu_y * mu_y)
    cov_xy = cov_norm * (xy - mu_x * mu_y)

    c1 = SSIM_K1**2  # data range 1
    c2 = SSIM_K2**2
    numerator = (2 * mu_x * mu_y + c1) * (2 * cov_xy + c2)
    denominator = (mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2)
    return (numerator / denominator).flatten(1).mean(dim=1).to(prediction.dtype)


def to_batch(images) -> Tensor:
    """(B, H, W, 3) or (H, W, 3) uint8/float arrays or tensors -> float (B, 3, H, W) in [0, 1]."""
    tensor = torch.as_tensor(images)
    if tensor.ndim == 3:
        tensor = tensor[None]
    if tensor.ndim != 4 or tensor.shape[-1] != 3:
        raise InputError(f"expected RGB images shaped (B, H, W, 3) or (H, W, 3), got {tuple(tensor.shape)}")
    if tensor.dtype == torch.uint8:
        tensor = tensor.float() / 255.0
    return tensor.float().permute(0, 3, 1, 2).contiguous()


def finite_or_none(value: float) -> float | None:
    """JSON-friendly number: None for NaN/inf."""
    value = float(value)
    return value if math.isfinite(value) else None
