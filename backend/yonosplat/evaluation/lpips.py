"""LPIPS (Zhang et al. 2018) with the VGG16 trunk, as the papers report it.

Our own torch modules; the weights come from two standard files:
  * the VGG16 ImageNet trunk: torchvision's ``vgg16-397923af.pth`` from the torch hub
    cache (``torch.hub.get_dir()/checkpoints``), an explicit path, or a download when the
    caller allows it;
  * the five calibrated linear heads: ``lpips/weights/v0.1/vgg.pth`` shipped inside the
    installed ``lpips`` package (located on disk; the package itself is never imported
    because it imports torchvision).

Semantics match ``lpips.LPIPS(net="vgg")(a, b, normalize=True)``: inputs in [0, 1] mapped
to [-1, 1], then lpips' scaling layer, unit-normalised features of relu1_2 .. relu5_3,
squared differences weighted by the heads, spatially averaged and summed over layers.
Without the trunk weights, LPIPS is unavailable -- never computed with random weights.
"""

from __future__ import annotations

import importlib.util
import os
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

from ..errors import CheckpointError

VGG16_FILE = "vgg16-397923af.pth"
VGG16_URL = f"https://download.pytorch.org/models/{VGG16_FILE}"
# Set to a file path to use a VGG16 trunk file kept elsewhere.
VGG16_ENV = "YONOSPLAT_VGG16_WEIGHTS"

# VGG16 "D" layout up to relu5_3: numbers are 3x3 conv widths, "M" a 2x2 max-pool.
_VGG16_LAYOUT = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512]
# Indices into torchvision's vgg16().features of relu1_2, relu2_2, relu3_3, relu4_3, relu5_3.
_TAPS = (3, 8, 15, 22, 29)
LAYER_CHANNELS = (64, 128, 256, 512, 512)

# lpips' ScalingLayer: maps [-1, 1] inputs to ImageNet-normalised ones.
_INPUT_SHIFT = (-0.030, -0.088, -0.188)
_INPUT_SCALE = (0.458, 0.448, 0.450)


class VGG16Features(nn.Module):
    """The convolutional part of VGG16, numbered like torchvision's ``features`` so its
    state dict loads directly; ``forward`` returns the five LPIPS activations."""

    def __init__(self):
        super().__init__()
        layers: list[nn.Module] = []
        in_channels = 3
        for item in _VGG16_LAYOUT:
            if item == "M":
                layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
            else:
                layers += [nn.Conv2d(in_channels, item, kernel_size=3, padding=1), nn.ReLU(inplace=False)]
                in_channels = item
        self.features = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> list[Tensor]:
        taps = []
        for index, layer in enumerate(self.features):
            x = layer(x)
            if index in _TAPS:
                taps.append(x)
        return taps


class LPIPS(nn.Module):
    """``LPIPS()(prediction, target)`` -> (B,) distances for (B, 3, H, W) images in [0, 1].

    Differentiable, so it can serve as a loss; its own parameters are frozen.
    """

    def __init__(self, trunk_state: dict[str, Tensor], head_state: dict[str, Tensor]):
        super().__init__()
        self.trunk = VGG16Features()
        wanted = {k: v for k, v in trunk_state.items() if k.startswith("features.")}
        missing, _ = self.trunk.load_state_dict(wanted, strict=False)
        if missing:
            raise CheckpointError(f"VGG16 trunk weights lack {missing[:3]}...; use torchvision's {VGG16_FILE}")
        heads = []
        for layer, channels in enumerate(LAYER_CHANNELS):
            weight = head_state.get(f"lin{layer}.model.1.weight")
            if weight is None or tuple(weight.shape) != (1, channels, 1, 1):
                raise CheckpointError(f"LPIPS head file lacks lin{layer} of {channels} channels; reinstall lpips 0.1.4")
            heads.append(nn.Parameter(weight.detach().float().clone()))
        self.heads = nn.ParameterList(heads)
        self.register_buffer("shift", torch.tensor(_INPUT_SHIFT).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor(_INPUT_SCALE).view(1, 3, 1, 1))
        self.requires_grad_(False)
        self.eval()

    def forward(self, prediction: Tensor, target: Tensor) -> Tensor:
        if prediction.shape != target.shape or prediction.ndim != 4 or prediction.shape[1] != 3:
            raise ValueError(f"lpips: expected two (B, 3, H, W) images of one shape, got {tuple(prediction.shape)} and {tuple(target.shape)}")
        inputs = torch.cat([prediction, target]).to(self.shift.dtype)
        inputs = ((2 * inputs - 1) - self.shift) / self.scale
        total = 0
        for features, head in zip(self.trunk(inputs), self.heads):
            a, b = features.chunk(2)
            a = a / (a.pow(2).sum(dim=1, keepdim=True).sqrt() + 1e-10)
            b = b / (b.pow(2).sum(dim=1, keepdim=True).sqrt() + 1e-10)
            total = total + ((a - b).pow(2) * head).sum(dim=1).mean(dim=(1, 2))
        return total


@dataclass
class LPIPSStatus:
    """The loaded metric, or None with the reason it is unavailable."""

    model: LPIPS | None
    reason: str | None = None
    trunk_path: str | None = None


def lpips_head_path() -> Path | None:
    """The installed lpips package's VGG head file, found without importing lpips."""
    spec = importlib.util.find_spec("lpips")
    if spec is None or not spec.submodule_search_locations:
        return None
    path = Path(list(spec.submodule_search_locations)[0]) / "weights" / "v0.1" / "vgg.pth"
    return path if path.is_file() else None


def vgg16_cache_path() -> Path:
    return Path(torch.hub.get_dir()) / "checkpoints" / VGG16_FILE


def _load_weights(path: Path, what: str) -> dict[str, Tensor]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt file, pickle that is not plain tensors, ...
        raise CheckpointError(f"cannot read the {what} file {path}: {exc}; delete it and fetch it again") from exc
    if not isinstance(state, dict):
        raise CheckpointError(f"the {what} file {path} holds a {type(state).__name__}, not a state dict")
    return state


def load_lpips(device: str | torch.device = "cpu", vgg_path: str | os.PathLike | None = None, allow_download: bool = False) -> LPIPSStatus:
    """Build the LPIPS metric if its weights are at hand; otherwise say why not.

    ``vgg_path`` (or the YONOSPLAT_VGG16_WEIGHTS variable) names a trunk file; by default
    the torch hub cache is searched and, with ``allow_download``, the file is fetched.
    """
    head_path = lpips_head_path()
    if head_path is None:
        return LPIPSStatus(None, "the lpips package (its linear-head weights) is not installed: pip install --no-deps lpips==0.1.4")

    explicit = vgg_path or os.environ.get(VGG16_ENV)
    trunk_path = Path(explicit) if explicit else vgg16_cache_path()
    try:
        if trunk_path.is_file():
            trunk = _load_weights(trunk_path, "VGG16 trunk")
        elif explicit:
            return LPIPSStatus(None, f"the VGG16 trunk weights file {trunk_path} does not exist")
        elif allow_download:
            try:
                trunk = torch.hub.load_state_dict_from_url(VGG16_URL, map_location="cpu", progress=True, weights_only=True)
            except Exception as exc:
                return LPIPSStatus(None, f"downloading {VGG16_URL} failed ({exc}); put {VGG16_FILE} in {trunk_path.parent}")
        else:
            return LPIPSStatus(
                None,
                f"VGG16 trunk weights {VGG16_FILE} not found in {trunk_path.parent}; download "
                f"{VGG16_URL} there (or allow downloads) to report LPIPS",
            )
        model = LPIPS(trunk, _load_weights(head_path, "LPIPS head")).to(device)
    except CheckpointError as exc:
        return LPIPSStatus(None, str(exc))
    return LPIPSStatus(model, None, str(trunk_path))
