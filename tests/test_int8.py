"""--dtype int8: which layers are quantised, how close the result stays to fp32's, and where
int8 is refused (CUDA, training, a model loaded in another precision)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from yonosplat import api
from yonosplat.core.cameras import Cameras
from yonosplat.errors import InputError
from yonosplat.evaluation.metrics import psnr
from yonosplat.io.images import collect_inputs, load_images
from yonosplat.model.layers import Block
from yonosplat.model.quantize import int8_modules, is_quantized
from yonosplat.precision import dtype_name, parse_dtype
from yonosplat.render import render

SAMPLES = Path(__file__).resolve().parents[1] / "backend" / "yonosplat" / "assets" / "samples" / "scene"


def test_int8_quantises_the_transformer_block_linears_and_nothing_else():
    fp32 = api.load_model(preset="tiny", device="cpu", dtype="fp32")
    int8 = api.load_model(preset="tiny", device="cpu", dtype="int8")
    expected = {f"{name}.{layer}" for name, m in fp32.named_modules() if isinstance(m, Block)
                for layer in ("attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2")}
    assert set(int8_modules(int8)) == expected
    assert any(name.startswith("backbone.encoder.") for name in expected)
    assert any(name.startswith("backbone.decoder.") for name in expected)
    assert is_quantized(int8) and not is_quantized(fp32)
    assert int8.info["dtype"] == "int8" and int8.info["dtype_reason"] == "asked for"
    # int8 Linear layers keep their weights outside parameters(): the count is taken before.
    assert int8.info["parameters"] == sum(p.numel() for p in fp32.parameters())
    assert sum(p.numel() for p in int8.parameters()) < int8.info["parameters"]

    # What sets the outputs' precision stays float32: norms, patch embeddings, the heads'
    # projections, the intrinsic and camera heads.
    kept = dict(int8.named_modules())
    for name, module in fp32.named_modules():
        if name in expected or not isinstance(module, (nn.Linear, nn.Conv2d, nn.LayerNorm)):
            continue
        assert type(kept[name]) is type(module), name
        assert kept[name].weight.dtype == torch.float32, name
    for head in ("point_head.proj", "gaussian_head.proj", "camera_head.fc_rot", "camera_head.fc_t",
                 "backbone.intrinsic_head.fc1", "point_decoder.linear_out", "backbone.encoder.blocks.0.norm1"):
        assert type(kept[head]) in (nn.Linear, nn.LayerNorm), head


def _cameras(recon) -> Cameras:
    """The result's own predicted cameras at the network's input size."""
    views = len(recon.c2w)
    return Cameras(recon.c2w.astype(np.float64), recon.model_intrinsics.astype(np.float64),
                   np.tile(np.array(recon.model_size), (views, 1)))


def _rotation_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = (np.trace(np.swapaxes(a[:, :3, :3], 1, 2) @ b[:, :3, :3], axis1=1, axis2=2) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def test_an_int8_reconstruction_agrees_with_fp32():
    # The bundled trained model: random weights lack the activation ranges that decide int8's error.
    images, names = load_images(collect_inputs([SAMPLES])[:3])
    scenes = {dtype: api.reconstruct(api.load_model(api.DEFAULT_MODEL, device="cpu", dtype=dtype), images,
                                     names=names, prune_threshold=0)
              for dtype in ("fp32", "int8")}
    fp32, int8 = scenes["fp32"], scenes["int8"]
    assert int8.info["dtype"] == "int8" and fp32.info["dtype"] == "float32"

    # Each result drawn at its own cameras, as a user sees it. 35 dB is the issue's bar (bf16's
    # level on the full network, benchmarks/results/model.md). This model measures 43 dB, so
    # kernel noise cannot flake it, while quantising the heads' output layers too measured
    # 30 dB and 4-bit weights less: both fail here.
    drawn = {dtype: render(recon.scene, _cameras(recon)).colors.permute(0, 3, 1, 2) for dtype, recon in scenes.items()}
    assert psnr(drawn["int8"], drawn["fp32"]).min().item() >= 35.0
    assert psnr(drawn["fp32"], torch.zeros_like(drawn["fp32"])).max().item() < 20  # something is drawn

    # Poses and focal, measured: below 0.02 degree (float32's resolution here), 0.13% of the
    # baseline, 0.02% of the focal. The bounds leave about 10x; int8 heads measured 0.46 degree and 1%.
    assert _rotation_deg(int8.c2w, fp32.c2w).max() < 0.25
    baseline = np.linalg.norm(fp32.c2w[:, :3, 3], axis=1).max()
    assert np.linalg.norm(int8.c2w[:, :3, 3] - fp32.c2w[:, :3, 3], axis=1).max() < 0.01 * baseline
    np.testing.assert_allclose(int8.predicted_focal, fp32.predicted_focal, rtol=0.005)


def test_cli_int8_writes_report_dtype_int8_without_torch_warnings(tmp_path):
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "yonosplat.cli", "reconstruct", str(SAMPLES / "view_00.jpg"),
                           "--preset", "tiny", "--device", "cpu", "--dtype", "int8", "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["dtype"] == "int8" and report["dtype_reason"] == "asked for"
    assert "deprecated" not in done.stderr and "Warning" not in done.stderr  # torch.ao's notices stay inside


@pytest.mark.parametrize("device", ["cuda", "mps"])
def test_int8_off_the_cpu_is_an_input_error(monkeypatch, device):
    monkeypatch.setattr(api, "resolve_device", lambda name: torch.device(device))  # as if this machine had one
    with pytest.raises(InputError, match=rf"int8 runs on the CPU only.*on {device} use --dtype bf16 or fp32"):
        api.load_model(preset="tiny", device=device, dtype="int8")


def test_training_with_int8_is_refused():
    from yonosplat.train.loop import TrainSettings, validate_settings

    with pytest.raises(InputError, match="--dtype int8 is for inference only"):
        validate_settings(TrainSettings(out="unused", preset="tiny", dtype="int8"))
    validate_settings(TrainSettings(out="unused", preset="tiny", dtype="fp32"))  # the rest of it is fine


def test_a_model_runs_only_in_the_precision_it_was_loaded_in():
    images = [np.full((224, 224, 3), 128, np.uint8)] * 2
    with pytest.raises(InputError, match="loaded as int8 and cannot run in bf16"):
        api.reconstruct(api.load_model(preset="tiny", device="cpu", dtype="int8"), images, dtype="bf16")
    with pytest.raises(InputError, match="int8 is chosen when the model is loaded"):
        api.reconstruct(api.load_model(preset="tiny", device="cpu", dtype="fp32"), images, dtype="int8")


def test_the_worker_loads_in_its_dtype():
    import io

    from yonosplat.worker.server import WorkerServer

    server = WorkerServer(io.BytesIO(), io.BytesIO(), preset="tiny", device="cpu", dtype="int8", log=lambda text: None)
    model = server._ensure_model(lambda stage, fraction: None)
    assert model.info["dtype"] == "int8" and is_quantized(model)


@pytest.mark.parametrize("spelling", ["int8", "INT8", " int8 ", torch.int8])
def test_parse_dtype_accepts_int8(spelling):
    assert parse_dtype(spelling) == torch.int8
    assert dtype_name(spelling) == "int8"


def test_quantised_layers_match_their_float_layers():
    # One block's error alone: int8 weights with a scale per output channel and 7-bit
    # activations (fbgemm's reduce_range) measure about 2% relative error on this random
    # 64-wide block; 5% would mean a wrong scale or a lost bias.
    from yonosplat.model.quantize import Int8Mlp, quantize_int8

    torch.manual_seed(0)
    block = Block(64, 2)
    x = torch.randn(2, 10, 64)
    with torch.no_grad():
        want = block.mlp(x), block.attn(x)
        quantize_int8(nn.ModuleList([block]))
        got = block.mlp(x), block.attn(x)
    assert isinstance(block.mlp, Int8Mlp)
    for a, b in zip(got, want):
        assert 0 < ((a - b).norm() / b.norm()).item() < 0.05
