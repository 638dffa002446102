"""--dtype auto: bf16 only where the hardware multiplies bf16 natively (feature flags injected)."""

from __future__ import annotations

import pytest

from yonosplat.precision import auto_dtype, cpu_flags


@pytest.mark.parametrize("flags, expected", [
    ({"avx2", "fma"}, "fp32"),                                   # AMD Zen 2/3, Intel client chips
    ({"avx2", "fma", "avx512f", "avx512bw"}, "fp32"),            # AVX-512 without bf16 (Skylake/Cascade Lake)
    ({"avx512f", "avx512_bf16"}, "bf16"),                        # Cooper Lake, Zen 4
    ({"avx512f", "amx_tile", "amx_bf16"}, "bf16"),               # Sapphire Rapids and later
    (set(), "fp32"),                                             # flags unreadable (macOS, Windows)
])
def test_cpu_choice_follows_native_bf16(flags, expected):
    dtype, why = auto_dtype("cpu", flags=frozenset(flags))
    assert dtype == expected
    assert why and ("native bf16" in why)


def test_cuda_choice_follows_bf16_support():
    assert auto_dtype("cuda", cuda_bf16=True)[0] == "bf16"
    assert auto_dtype("cuda", cuda_bf16=False)[0] == "fp32"
    assert auto_dtype("mps")[0] == "fp32"


def test_this_machines_flags_are_read():
    import platform

    if platform.system() == "Linux":
        assert "sse2" in cpu_flags() or "fp" in cpu_flags() or "neon" in cpu_flags() or "asimd" in cpu_flags()
