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


def _reconstruct(tmp_path, *extra):
    import json
    import subprocess
    import sys
    from pathlib import Path

    samples = Path(__file__).resolve().parents[1] / "backend" / "yonosplat" / "assets" / "samples" / "scene"
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "yonosplat.cli", "reconstruct", str(samples / "view_00.jpg"),
                           "--preset", "tiny", "--out", str(out), *extra], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads((out / "report.json").read_text()), done


def test_reconstruct_defaults_to_auto_and_reports_the_choice(tmp_path):
    report, _ = _reconstruct(tmp_path)
    chosen, why = auto_dtype("cpu")
    assert report["dtype"] == {"fp32": "float32", "bf16": "bfloat16"}[chosen]
    assert report["dtype_reason"] == why


def test_explicit_bf16_without_native_bf16_warns_in_one_line(tmp_path):
    report, done = _reconstruct(tmp_path, "--dtype", "bf16")
    assert report["dtype"] == "bfloat16"  # it runs as asked
    warned = [line for line in done.stderr.splitlines() if "emulated" in line]
    if auto_dtype("cpu")[0] == "bf16":
        assert warned == []
    else:
        assert len(warned) == 1 and warned[0].startswith("warning: bf16 on this cpu is emulated")
        assert "UserWarning" not in done.stderr
