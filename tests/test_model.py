"""The network: the official layout, the presets, ICE harmonics and numerical modes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from yonosplat.model import YoNoSplat, get_preset, to_world
from yonosplat.model.heads import rotation_from_9d
from yonosplat.model.ice import pixel_rays, real_spherical_harmonics

REFERENCE = Path("/work/shared/reference/official_state_dict.json")
if not REFERENCE.exists():
    REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference" / "official_state_dict.json"


@pytest.mark.skipif(not REFERENCE.exists(), reason="shared/reference/official_state_dict.json not present")
def test_official_preset_has_the_released_tensor_layout():
    reference = json.loads(REFERENCE.read_text())
    with torch.device("meta"):  # no memory: shapes only
        model = YoNoSplat(get_preset("official"))
    ours = {"encoder." + k: list(v.shape) for k, v in model.state_dict().items()}
    assert sorted(ours) == sorted(reference)
    assert all(ours[k] == reference[k] for k in reference)
    assert sum(math.prod(s) for s in ours.values()) == 964_975_810


def test_real_spherical_harmonics_are_orthonormal():
    # Gauss-Legendre in cos(theta) x uniform in phi integrates these polynomials exactly.
    nodes, weights = np.polynomial.legendre.leggauss(12)
    phi = (np.arange(24) + 0.5) * 2 * np.pi / 24
    z, ph = np.meshgrid(nodes, phi, indexing="ij")
    w = np.outer(weights, np.full(24, 2 * np.pi / 24))
    s = np.sqrt(1 - z**2)
    dirs = torch.from_numpy(np.stack([s * np.cos(ph), s * np.sin(ph), z], -1)).double()
    basis = real_spherical_harmonics(dirs, 4).reshape(-1, 25)
    gram = basis.T @ (basis * torch.from_numpy(w).reshape(-1, 1))
    assert torch.allclose(gram, torch.eye(25, dtype=torch.float64), atol=1e-10)


def test_spherical_harmonics_sign_convention_of_the_released_model():
    d = torch.tensor([[0.3, -0.4, 0.866]]).double()
    d = d / d.norm()
    x, y, z = d[0]
    sh = real_spherical_harmonics(d, 2)[0]
    c1 = 0.4886025119029199
    expected = [0.28209479177387814, -c1 * y, c1 * z, -c1 * x, 1.0925484305920792 * x * y, -1.0925484305920792 * y * z,
                0.31539156525252005 * (3 * z * z - 1), -1.0925484305920792 * x * z, 0.5462742152960396 * (x * x - y * y)]
    assert torch.allclose(sh, torch.stack([torch.as_tensor(e, dtype=torch.float64) for e in expected]), atol=1e-12)


def test_pixel_rays_go_through_pixel_centres():
    K = torch.tensor([[0.8, 0.0, 0.45], [0.0, 1.1, 0.55], [0.0, 0.0, 1.0]])
    rays = pixel_rays(K, 4, 6)  # H=4, W=6
    # Project back: u = fx * x/z + cx must give the normalised pixel centre.
    u = K[0, 0] * rays[..., 0] / rays[..., 2] + K[0, 2]
    v = K[1, 1] * rays[..., 1] / rays[..., 2] + K[1, 2]
    assert torch.allclose(u[0], (torch.arange(6) + 0.5) / 6, atol=1e-6)
    assert torch.allclose(v[:, 0], (torch.arange(4) + 0.5) / 4, atol=1e-6)
    assert torch.allclose(rays.norm(dim=-1), torch.ones(4, 6))


def test_svd_rotation_is_a_rotation_and_fixes_rotations():
    m = torch.randn(16, 9, generator=torch.Generator().manual_seed(0))
    r = rotation_from_9d(m)
    assert torch.allclose(r @ r.transpose(-1, -2), torch.eye(3).expand(16, 3, 3), atol=1e-5)
    assert torch.allclose(torch.linalg.det(r), torch.ones(16), atol=1e-5)
    # A rotation (rows already unit) maps to itself.
    assert torch.allclose(rotation_from_9d(r.reshape(16, 9)), r, atol=1e-5)


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return YoNoSplat(get_preset("tiny")).eval()


def test_tiny_forward_shapes_and_gaussian_order(tiny):
    images = torch.rand(1, 2, 3, 56, 84)
    with torch.no_grad():
        out = tiny(images)
    assert out.local_means.shape == (1, 2, 56 * 84, 3)
    assert out.sh.shape == (1, 2, 56 * 84, 1, 3)
    assert torch.allclose(out.c2w[:, 0], torch.eye(4), atol=1e-5)  # relative to view 0
    assert bool((out.local_means[..., 2] > 0).all())  # depth = exp(.) > 0
    assert torch.allclose(out.rotations.norm(dim=-1), torch.ones(1), atol=1e-4)
    assert float(out.scales.max()) <= 0.3
    g = to_world(out, out.c2w)
    assert g.means.shape == (1, 2 * 56 * 84, 3)
    # View-major order: the first H*W Gaussians are view 0's, placed by the identity pose.
    assert torch.allclose(g.means[0, : 56 * 84], out.local_means[0, 0], atol=1e-5)


def test_a_float16_checkpoint_loads_as_float32_and_agrees(tiny, tmp_path):
    """tools/gpu_run.py returns its trained model in float16 (half the bytes); loading
    turns every tensor back into float32, so the layers never mix types."""
    import copy

    from yonosplat.checkpoint import load_checkpoint, save_checkpoint

    path = save_checkpoint(copy.deepcopy(tiny).half(), tmp_path / "half.safetensors", meta={"trained": True})
    assert path.stat().st_size < 0.6 * sum(p.numel() * 4 for p in tiny.state_dict().values())
    loaded, _ = load_checkpoint(path)
    assert {t.dtype for t in loaded.state_dict().values() if t.is_floating_point()} == {torch.float32}
    images = torch.rand(1, 2, 3, 56, 56, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        ours, full = loaded.eval()(images), tiny(images)
    rel = (ours.local_means - full.local_means).norm() / full.local_means.norm()
    assert 0 < float(rel) < 1e-2  # float16 rounding of the weights, nothing more


def test_head_chunking_and_bf16_agree_with_fp32(tiny):
    images = torch.rand(1, 3, 3, 56, 56, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        full = tiny(images)
        chunked = tiny(images, head_chunk=1)
        bf16 = tiny(images, autocast_dtype=torch.bfloat16)
    assert torch.allclose(full.local_means, chunked.local_means, atol=1e-5)
    rel = (bf16.local_means - full.local_means).norm() / full.local_means.norm()
    assert float(rel) < 0.05


def test_given_intrinsics_condition_the_network(tiny):
    # ICE starts at zero in a fresh network; give it weights so the embedding matters.
    model = YoNoSplat(get_preset("tiny")).eval()
    torch.nn.init.normal_(model.backbone.intrinsics_embed_layer.proj.weight, std=0.05)
    images = torch.rand(1, 2, 3, 56, 56)
    K_a = torch.tensor([[0.7, 0, 0.5], [0, 0.7, 0.5], [0, 0, 1.0]]).expand(1, 2, 3, 3)
    K_b = torch.tensor([[1.4, 0, 0.5], [0, 1.4, 0.5], [0, 0, 1.0]]).expand(1, 2, 3, 3)
    with torch.no_grad():
        a, b = model(images, K_a), model(images, K_b)
    assert torch.allclose(a.intrinsics_used, K_a)
    assert not torch.allclose(a.local_means, b.local_means)


def test_image_size_must_be_a_multiple_of_the_patch(tiny):
    with pytest.raises(ValueError, match="multiple of the patch size"):
        tiny(torch.rand(1, 1, 3, 50, 56))


def test_bf16_weight_storage_matches_autocast_and_keeps_outputs_fp32(tiny):
    """store_matmul_weights(bf16) is the fast inference path: the transformers' matmul weights
    live in bf16, everything else (norms, layer scales, output layers) stays fp32, and the
    result equals plain bf16 autocast of the fp32 model up to rounding."""
    import copy

    images = torch.rand(1, 2, 3, 56, 56, generator=torch.Generator().manual_seed(3))
    stored = copy.deepcopy(tiny).store_matmul_weights(torch.bfloat16)
    assert stored.matmul_dtype == torch.bfloat16
    assert stored.backbone.decoder[0].attn.qkv.weight.dtype == torch.bfloat16
    assert stored.backbone.decoder[0].norm1.weight.dtype == torch.float32
    assert stored.point_head.proj.weight.dtype == torch.float32
    bf16_bytes = sum(p.numel() * p.element_size() for p in stored.parameters())
    assert bf16_bytes < 0.6 * sum(p.numel() * p.element_size() for p in tiny.parameters())
    with torch.no_grad():
        autocast = tiny(images, autocast_dtype=torch.bfloat16)
        fast = stored(images)  # turns bf16 autocast on by itself
    assert fast.local_means.dtype == torch.float32
    rel = (fast.local_means - autocast.local_means).norm() / autocast.local_means.norm()
    assert float(rel) < 1e-2
    with pytest.raises(ValueError, match="stores its weights in torch.bfloat16"):
        stored(images, autocast_dtype=torch.float16)


@pytest.mark.skipif(not (torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()),
                    reason="no oneDNN bf16 on this CPU")
def test_bf16_inference_fuses_bias_and_gelu_into_the_gemm_and_agrees_with_the_plain_path(tiny, monkeypatch):
    """In the bf16 mode on the CPU, each MLP's first linear layer runs as one oneDNN kernel
    with bias and GELU in its epilogue, and each LayerScale residual as one addcmul; the
    results equal the op-by-op path up to bf16 rounding."""
    import copy

    from torch.profiler import ProfilerActivity, profile

    import yonosplat.model.layers as layers

    images = torch.rand(1, 2, 3, 56, 56, generator=torch.Generator().manual_seed(5))
    stored = copy.deepcopy(tiny).store_matmul_weights(torch.bfloat16)
    with torch.inference_mode():
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            fused = stored(images)
        monkeypatch.setattr(layers, "FUSED_CPU_KERNELS", False)
        plain = stored(images)
    calls = {event.key: event.count for event in prof.key_averages()}
    # Every transformer MLP (bf16 weights); not the intrinsic head's, which stays float32.
    mlp_blocks = sum(isinstance(m, layers.Mlp) and m.fc1.weight.dtype == torch.bfloat16 for m in stored.modules())
    scaled_blocks = sum(isinstance(m, layers.LayerScale) for m in stored.modules())
    assert calls.get("mkldnn::_linear_pointwise") == mlp_blocks
    assert calls.get("aten::addcmul") == scaled_blocks  # one per LayerScale: its residual update
    for a, b in ((fused.local_means, plain.local_means), (fused.sh, plain.sh), (fused.c2w, plain.c2w)):
        assert float((a - b).norm() / b.norm()) < 1e-2
    # With autograd on, the op-by-op path runs (the fused kernel has no backward).
    out = stored(images)
    out.local_means.float().mean().backward()
    assert stored.backbone.decoder[0].mlp.fc1.weight.grad is not None
