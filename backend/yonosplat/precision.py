"""Which device and precision to run on: the one parser of --device and --dtype, and the
"auto" choice of precision: bf16 only where the hardware multiplies bf16 matrices
natively, fp32 elsewhere.

On a CPU without AMX or AVX512_BF16, bf16 matrix products are emulated: slower than
fp32 and less accurate, with nothing gained in exchange.

int8 (CPU inference only: the transformers' Linear layers in int8, model/quantize.py) is
chosen explicitly; "auto" does not pick it (benchmarks/results/int8.md says why).
"""

from __future__ import annotations

import platform
from functools import lru_cache
from typing import TYPE_CHECKING

from .errors import InputError

if TYPE_CHECKING:  # torch is imported inside the functions that need it: reading CPU flags does not
    import torch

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


# --dtype: every accepted spelling and the name it stands for. "auto" is decided per device
# by auto_dtype. fp16 is left out on purpose: nothing records or tests it.
DTYPE_SPELLINGS = {"auto": "auto", "fp32": "fp32", "float32": "fp32", "bf16": "bf16", "bfloat16": "bf16",
                   "int8": "int8"}
DTYPE_CHOICES = "auto, fp32, bf16 or int8 (float32 and bfloat16 work too; int8: CPU inference only)"


def dtype_name(dtype: str | torch.dtype | None) -> str:
    """"auto", "fp32", "bf16" or "int8" for a --dtype value: a spelling of DTYPE_SPELLINGS (any
    case), torch.float32, torch.bfloat16 or torch.int8; None means fp32. Raises InputError for
    anything else."""
    import torch

    if dtype is None:
        return "fp32"
    if isinstance(dtype, torch.dtype):
        name = {torch.float32: "fp32", torch.bfloat16: "bf16", torch.int8: "int8"}.get(dtype)
    else:
        name = DTYPE_SPELLINGS.get(str(dtype).strip().lower())
    if name is None:
        raise InputError(f"--dtype {dtype!r} is not a supported precision; choose {DTYPE_CHOICES}")
    return name


def parse_dtype(dtype: str | torch.dtype | None, device: str | torch.device = "cpu") -> torch.dtype:
    """The torch dtype of a --dtype value; "auto" picks bf16 or fp32 for ``device`` (auto_dtype).

    int8 gives torch.int8, the dtype of the quantised weights, never an autocast dtype: its
    activations stay float32, and each caller decides what int8 means for it (load_model
    quantises, training refuses it)."""
    import torch

    name = dtype_name(dtype)
    if name == "auto":
        name = auto_dtype(torch.device(device).type)[0]
    return {"bf16": torch.bfloat16, "int8": torch.int8}.get(name, torch.float32)


DEVICE_CHOICES = "auto, cpu, cuda, cuda:N or mps"


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """The torch device for a --device value: "auto" (the CUDA GPU when torch sees one, else
    the CPU), "cpu", "cuda", "cuda:N", "mps" or a torch.device. Raises InputError naming the
    value and what to use instead when it is malformed or this machine lacks that device."""
    import torch

    text = str(device).strip().lower()
    if text == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        parsed = torch.device(text)
    except (RuntimeError, ValueError):  # torch's error for an unknown name is a wall of device types
        raise InputError(f"--device {device!r} is not a device; use {DEVICE_CHOICES}") from None
    if parsed.type not in ("cpu", "cuda", "mps"):
        raise InputError(f"--device {device!r}: yonosplat runs on {DEVICE_CHOICES}, not {parsed.type}")
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(f"--device {device}: this torch build sees no CUDA GPU; use --device cpu")
        count = torch.cuda.device_count()
        if parsed.index is not None and parsed.index >= count:
            raise InputError(f"--device {device}: this machine has {count} CUDA GPU{'s' if count > 1 else ''} "
                             f"(cuda:0 to cuda:{count - 1}); use one of those or --device cuda")
    if parsed.type == "mps" and not torch.backends.mps.is_available():
        raise InputError(f"--device {device}: MPS (Apple silicon GPU) is not available here; use --device cpu")
    return parsed
