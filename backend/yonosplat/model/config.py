"""Network sizes. One code path serves every size; a preset only changes the numbers.

`official` reproduces the released YoNoSplat layout tensor for tensor (DINOv2 ViT-L/14 with
registers, 36 alternating frame/global decoder blocks, 5-block heads). The small presets
keep the same structure for CPU tests and for training on modest hardware.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..errors import InputError


@dataclass(frozen=True)
class ModelConfig:
    name: str = "official"
    image_size: tuple[int, int] = (224, 224)  # (height, width) the model was trained for
    patch_size: int = 14
    # DINOv2 encoder.
    embed_dim: int = 1024  # shared by encoder and decoder (ICE is added between them)
    encoder_depth: int = 24
    encoder_heads: int = 16
    encoder_registers: int = 4
    pos_embed_size: int = 518  # pretraining resolution of the position embedding
    # Alternating frame/global decoder.
    decoder_depth: int = 36
    decoder_heads: int = 16
    decoder_registers: int = 5
    rope_frequency: float = 100.0
    # Heads (centre, Gaussian parameters, camera).
    head_dim: int = 1024
    head_depth: int = 5
    head_heads: int = 16
    camera_dim: int = 512
    upsample: int = 2  # patch tokens are upsampled by this factor before the heads
    mlp_ratio: float = 4.0
    # Intrinsic conditioning and Gaussian parameterisation.
    ice_degree: int = 4  # real spherical harmonics of the ray direction up to this degree
    sh_degree: int = 0
    scale_multiplier: float = 0.001
    scale_max: float = 0.3

    @property
    def head_patch_size(self) -> int:
        return self.patch_size // self.upsample

    @property
    def num_sh(self) -> int:
        return (self.sh_degree + 1) ** 2

    @property
    def gaussian_channels(self) -> int:
        # opacity logit, 3 scales, quaternion, SH coefficients per colour channel
        return 1 + 3 + 4 + 3 * self.num_sh

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "ModelConfig":
        """A config from a file, every field checked (type, range, agreement with the others)
        before anything is built from it: ValueError names the first bad field."""
        if not isinstance(data, dict):
            raise ValueError(f"the config must be an object of field: value, got {type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown model config keys {unknown}")
        values = dict(data)
        if "image_size" in values:
            size = values["image_size"]
            if not isinstance(size, (list, tuple)) or len(size) != 2:
                raise ValueError(f"image_size must be [height, width], got {size!r}")
            values["image_size"] = tuple(size)
        for name, value in values.items():
            _check_field(name, value)
        config = cls(**values)
        config.check_consistent()
        return config

    def check_consistent(self) -> None:
        """ValueError unless the fields fit together (heads divide widths, the patch splits evenly)."""
        for dim, heads in (("embed_dim", "encoder_heads"), ("embed_dim", "decoder_heads"), ("head_dim", "head_heads")):
            width, count = getattr(self, dim), getattr(self, heads)
            if width % count or (width // count) % 2:
                raise ValueError(f"{dim} {width} does not split into {heads} {count} heads of an even width")
        if self.patch_size % self.upsample:
            raise ValueError(f"patch_size {self.patch_size} is not a multiple of upsample {self.upsample}")
        for side in self.image_size:
            if side % self.patch_size:
                raise ValueError(f"image_size {list(self.image_size)} is not a multiple of patch_size {self.patch_size}")


# Field -> (type, lowest, highest). Far beyond any real network, small enough that building
# one from a hostile file cannot take minutes: the tensors are compared with it afterwards.
FIELD_RANGES: dict[str, tuple[type, float, float]] = {
    "patch_size": (int, 1, 64), "embed_dim": (int, 2, 8192), "encoder_depth": (int, 1, 64),
    "encoder_heads": (int, 1, 128), "encoder_registers": (int, 0, 64), "pos_embed_size": (int, 1, 4096),
    "decoder_depth": (int, 1, 128), "decoder_heads": (int, 1, 128), "decoder_registers": (int, 0, 64),
    "rope_frequency": (float, 1e-3, 1e9), "head_dim": (int, 2, 8192), "head_depth": (int, 1, 32),
    "head_heads": (int, 1, 128), "camera_dim": (int, 1, 8192), "upsample": (int, 1, 16),
    "mlp_ratio": (float, 0.01, 16.0), "ice_degree": (int, 0, 8), "sh_degree": (int, 0, 3),
    "scale_multiplier": (float, 1e-9, 1e3), "scale_max": (float, 1e-9, 1e3),
}
MAX_MODEL_IMAGE_SIDE = 4096


def _check_field(name: str, value) -> None:
    if name == "name":
        if not isinstance(value, str) or not value or len(value) > 200:
            raise ValueError(f"name must be a short non-empty string, got {value!r:.80}")
        return
    if name == "image_size":
        for side in value:
            if isinstance(side, bool) or not isinstance(side, int) or not 1 <= side <= MAX_MODEL_IMAGE_SIDE:
                raise ValueError(f"image_size {list(value)!r:.80}: give two whole numbers from 1 to {MAX_MODEL_IMAGE_SIDE}")
        return
    kind, low, high = FIELD_RANGES[name]
    allowed = (int,) if kind is int else (int, float)
    if isinstance(value, bool) or not isinstance(value, allowed) or not low <= value <= high:
        what = "a whole number" if kind is int else "a number"
        raise ValueError(f"{name} must be {what} from {low:g} to {high:g}, got {value!r:.80}")


PRESETS: dict[str, ModelConfig] = {
    "official": ModelConfig(),
    # ~16M parameters: small enough to train on a CPU.
    "small": ModelConfig(
        name="small", embed_dim=256, encoder_depth=6, encoder_heads=4, pos_embed_size=224,
        decoder_depth=8, decoder_heads=4, head_dim=192, head_depth=2, head_heads=4, camera_dim=128,
    ),
    # ~5M parameters (21 MB in float32): the largest size that fits a bundled model (25 MB).
    "compact": ModelConfig(
        name="compact", embed_dim=192, encoder_depth=3, encoder_heads=3, pos_embed_size=224,
        decoder_depth=4, decoder_heads=3, head_dim=96, head_depth=2, head_heads=2, camera_dim=64,
    ),
    # ~1M parameters: for tests.
    "tiny": ModelConfig(
        name="tiny", embed_dim=64, encoder_depth=2, encoder_heads=2, pos_embed_size=224,
        decoder_depth=4, decoder_heads=2, head_dim=64, head_depth=1, head_heads=2, camera_dim=32,
    ),
}


def get_preset(name: str) -> ModelConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise InputError(f"unknown model preset {name!r}; choose one of {sorted(PRESETS)}") from None
