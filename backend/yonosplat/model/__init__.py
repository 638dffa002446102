"""The YoNoSplat network (torch)."""

from .config import PRESETS, ModelConfig, get_preset
from .gaussians import to_world
from .network import NetworkOutput, YoNoSplat

__all__ = ["PRESETS", "ModelConfig", "get_preset", "to_world", "NetworkOutput", "YoNoSplat"]
