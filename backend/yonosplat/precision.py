"""Which floating-point precision suits this machine: bf16 only where the hardware
multiplies bf16 matrices natively, fp32 elsewhere.

On a CPU without AMX or AVX512_BF16, bf16 matrix products are emulated: slower than
fp32 and less accurate, with nothing gained in exchange.
"""

from __future__ import annotations

import platform
from functools import lru_cache

# CPU flags (Linux /proc/cpuinfo names) that mean native bf16 matrix products.
NATIVE_BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


@lru_cache(maxsize=1)
def cpu_flags() -> frozenset[str]:
    """This CPU's feature flags (Linux); empty where they cannot be read."""
    if platform.system() != "Linux":
        return frozenset()
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as handle:
            for line in handle:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def auto_dtype(device: str, flags: frozenset[str] | None = None, cuda_bf16: bool | None = None) -> tuple[str, str]:
    """("bf16" or "fp32", why) for a torch device type ("cpu", "cuda", "mps").

    ``flags`` and ``cuda_bf16`` stand in for this machine's CPU flags and CUDA bf16
    support (tests inject them).
    """
    if device == "cuda":
        if cuda_bf16 is None:
            import torch

            cuda_bf16 = torch.cuda.is_bf16_supported()
        return ("bf16", "the GPU has bf16 tensor cores") if cuda_bf16 else ("fp32", "the GPU has no native bf16")
    if device == "cpu":
        flags = cpu_flags() if flags is None else flags
        native = [flag for flag in NATIVE_BF16_CPU_FLAGS if flag in flags]
        if native:
            return "bf16", f"the CPU has native bf16 matrix products ({', '.join(native)})"
        return "fp32", "the CPU has no native bf16 (no AMX or AVX512_BF16): bf16 would be emulated and slower"
    return "fp32", f"fp32 is the safe choice on {device}"
