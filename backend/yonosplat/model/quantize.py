"""int8 inference on the CPU: the transformers' Linear layers with int8 weights and int8
activations quantised on the fly (dynamic quantisation); everything else stays float32.

    model = quantize_int8(YoNoSplat(cfg).eval())   # what load_model(dtype="int8") does

Which layers: the qkv, proj, fc1 and fc2 of every transformer Block (the DINOv2 encoder,
the frame/global decoder and the blocks of the three head decoders): nearly all of the
weights and of the matrix FLOPs. The patch embeddings, the head decoders' input and
output projections, the pixel heads, the intrinsic head, the camera head, every
LayerNorm and LayerScale stay float32: they are cheap, and they set the outputs'
precision (poses, focal, Gaussian parameters) and the residual stream's.

Why torch.ao's dynamic quantised Linear (fbgemm/x86 kernels) and not torchao: on an AVX2
CPU with torch 2.13 and torchao 0.18, torch.ao's int8 Linear was the only int8 path that beat
fp32 on the network's MLP shape; torchao's Int8DynamicActivationInt8WeightConfig is only
fast under torch.compile, and torch._int_mm and oneDNN's qlinear were slower than fp32
(docs/performance.md, "int8"). torch.ao's modules
are deprecated (the quantised tensors they hold are to be removed in a future torch), so
they are used here and nowhere else, their warnings are silenced here only, and torch is
pinned (tools/requirements.txt): a torch upgrade that drops them breaks this one module,
and tests/test_int8.py says so.
"""

from __future__ import annotations

import warnings

import torch
from torch import Tensor, nn

from ..errors import InputError
from .layers import Block, Mlp


def quantize_int8(model: nn.Module) -> nn.Module:
    """Replace, in place, the Linear layers of every transformer Block of ``model`` with
    int8 dynamic-quantised ones (per-output-channel weight scales). CPU only, inference
    only: the int8 layers have no gradients. Returns ``model``."""
    _torch_ao()  # a torch without the modules fails here, before anything is replaced
    with warnings.catch_warnings():
        # torch.ao's deprecation notices: the choice is documented above, not the user's to act on.
        warnings.filterwarnings("ignore", message=r".*(deprecated|will be removed).*")
        for block in [m for m in model.modules() if isinstance(m, Block)]:
            block.attn.qkv = _int8_linear(block.attn.qkv)
            block.attn.proj = _int8_linear(block.attn.proj)
            block.mlp = Int8Mlp(block.mlp)
    return model


def is_quantized(model: nn.Module) -> bool:
    """True for a model that quantize_int8 converted."""
    return any(isinstance(m, Int8Mlp) for m in model.modules())


def int8_modules(model: nn.Module) -> list[str]:
    """Names of the int8 Linear layers in ``model`` (for tests and reports)."""
    DynamicLinear, _ = _torch_ao()
    return [name for name, m in model.named_modules() if isinstance(m, DynamicLinear)]


class Int8Mlp(nn.Module):
    """An Mlp whose fc1 and fc2 are int8. It has its own forward because Mlp's bf16 fast
    path reads fc1.weight.dtype, and a quantised Linear's weight is a method."""

    def __init__(self, mlp: Mlp):
        super().__init__()
        self.fc1 = _int8_linear(mlp.fc1)
        self.act = mlp.act
        self.fc2 = _int8_linear(mlp.fc2)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


def _torch_ao():
    """torch.ao's dynamic int8 Linear and its per-channel qconfig; an InputError on a torch
    that has dropped them (the pinned one has them)."""
    try:
        from torch.ao.nn.quantized.dynamic import Linear as DynamicLinear
        from torch.ao.quantization import per_channel_dynamic_qconfig
    except ImportError as exc:
        raise InputError(f"--dtype int8 needs torch.ao's dynamic quantisation, which torch {torch.__version__} "
                         f"no longer has ({exc}); use --dtype fp32 or bf16, or the torch pinned in "
                         "tools/requirements.txt") from None
    return DynamicLinear, per_channel_dynamic_qconfig


def _int8_linear(linear: nn.Linear) -> nn.Module:
    DynamicLinear, per_channel_dynamic_qconfig = _torch_ao()
    # One scale per output channel: each row keeps its own resolution instead of the largest
    # row's; the fbgemm kernel is the same as for one scale per tensor.
    linear.qconfig = per_channel_dynamic_qconfig
    with torch.no_grad():
        return DynamicLinear.from_float(linear.float())
