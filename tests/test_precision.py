"""--dtype auto: bf16 only where the hardware multiplies bf16 natively (feature flags injected);
the one parser of --device and of --dtype, and the errors they give."""

from __future__ import annotations

import pytest
import torch

from yonosplat.errors import InputError
from yonosplat.precision import auto_dtype, cpu_flags, parse_dtype, resolve_device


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


# ------------------------------------------------------------------ --device and --dtype: one parser each

def test_device_names_that_need_no_gpu():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(" CPU ") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")


@pytest.mark.parametrize("name", ["gpu", "", "cuda:x", "xpu", "meta"])
def test_a_bad_device_name_is_an_input_error_naming_it(name):
    with pytest.raises(InputError, match="auto, cpu, cuda, cuda:N or mps") as caught:
        resolve_device(name)
    assert repr(name) in str(caught.value)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
@pytest.mark.parametrize("name", ["cuda", "cuda:0"])
def test_cuda_on_a_machine_without_it_says_use_cpu(name):
    with pytest.raises(InputError, match="use --device cpu") as caught:
        resolve_device(name)
    assert f"--device {name}:" in str(caught.value)


def test_a_gpu_index_out_of_range_says_how_many_there_are(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    with pytest.raises(InputError, match=r"--device cuda:2: this machine has 2 CUDA GPUs \(cuda:0 to cuda:1\)"):
        resolve_device("cuda:2")


def test_mps_where_it_is_missing_says_use_cpu(monkeypatch):
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: False)
    with pytest.raises(InputError, match="--device mps: .*use --device cpu"):
        resolve_device("mps")


def test_every_command_uses_the_one_device_parser():
    from yonosplat import api
    from yonosplat.train import ddp

    assert api.resolve_device is resolve_device
    with pytest.raises(InputError, match="--device 'gpu' is not a device"):
        ddp.device_for_process("gpu", ddp.DistributedContext())
    with pytest.raises(InputError, match="--device 'gpu' is not a device"):
        api.load_model(preset="tiny", device="gpu")


@pytest.mark.parametrize("spelling, expected", [
    ("fp32", torch.float32), ("float32", torch.float32), ("FP32", torch.float32), (torch.float32, torch.float32),
    (None, torch.float32), ("bf16", torch.bfloat16), ("bfloat16", torch.bfloat16), ("BF16", torch.bfloat16),
    (torch.bfloat16, torch.bfloat16), ("int8", torch.int8), ("INT8", torch.int8), (torch.int8, torch.int8),
])
def test_dtype_spellings(spelling, expected):
    assert parse_dtype(spelling) == expected


def test_dtype_auto_follows_the_device():
    assert parse_dtype("auto", "cpu") == {"fp32": torch.float32, "bf16": torch.bfloat16}[auto_dtype("cpu")[0]]
    assert parse_dtype("AUTO", torch.device("cpu")) == parse_dtype("auto", "cpu")


@pytest.mark.parametrize("spelling", ["fp16", "float16", "half", "", "bf32", "int4", "qint8",
                                      torch.float16, torch.float64, torch.uint8])
def test_other_dtypes_are_input_errors_listing_the_choices(spelling):
    with pytest.raises(InputError, match=r"choose auto, fp32, bf16 or int8") as caught:
        parse_dtype(spelling)
    assert repr(spelling) in str(caught.value)
    assert isinstance(caught.value, ValueError)  # API callers may catch ValueError


def test_training_and_loading_read_dtype_the_same_way():
    from yonosplat import api
    from yonosplat.train.loop import training_dtype

    assert training_dtype("bfloat16") == torch.bfloat16 and training_dtype("float32") is None
    with pytest.raises(InputError, match="int8 is for inference only"):
        training_dtype("int8")
    for call in (lambda: training_dtype("fp16"), lambda: api.load_model(preset="tiny", dtype="fp16")):
        with pytest.raises(InputError, match=r"--dtype 'fp16' is not a supported precision; choose auto, fp32, bf16 or int8"):
            call()
