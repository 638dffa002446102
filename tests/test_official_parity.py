"""Parity with the authors' implementation, at full size (on demand: YONOSPLAT_TEST_FULL=1).

tests/fixtures/official_reference.npz holds outputs of the official YoNoSplat code (commit
8bbbfa8, run on CPU in fp32) for seeded random weights and images, in the calibrated and
the uncalibrated mode, at every 379th Gaussian. The weights come from `seeded_weights`
below, a recipe keyed by tensor name so both implementations get identical tensors. The
official code itself is not part of this repository.
About 4 GB of memory and a minute on two cores.
"""

from __future__ import annotations

import math
import os
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch

from yonosplat.model import YoNoSplat, get_preset, to_world

FIXTURE = Path(__file__).parent / "fixtures" / "official_reference.npz"
pytestmark = pytest.mark.skipif(os.environ.get("YONOSPLAT_TEST_FULL") != "1",
                                reason="full-size parity test: set YONOSPLAT_TEST_FULL=1")


def seeded_weights(named: list[tuple[str, tuple[int, ...]]]) -> dict[str, torch.Tensor]:
    out = {}
    for name, shape in named:
        g = torch.Generator().manual_seed(zlib.crc32(name.encode()))
        if name.endswith("gamma"):
            t = 0.1 + 0.05 * torch.rand(shape, generator=g)
        elif "norm" in name and name.endswith("weight"):
            t = 1 + 0.1 * torch.randn(shape, generator=g)
        elif len(shape) == 1:
            t = 0.02 * torch.randn(shape, generator=g)
        else:
            t = torch.randn(shape, generator=g) / math.sqrt(math.prod(shape[1:]))
        out[name] = t
    # Keep the random focal head positive so that the uncalibrated K is invertible.
    out["backbone.intrinsic_head.fc2.bias"] = torch.full((2,), 0.8)
    out["backbone.intrinsic_head.fc2.weight"] = out["backbone.intrinsic_head.fc2.weight"] * 0.1
    return out


def _relative(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-12))


def seeded_model(preset: str = "official") -> YoNoSplat:
    """The network with `seeded_weights`, in eval mode (also tests/test_cuda.py's and
    benchmarks/bench_official_speed.py --weights seeded)."""
    with torch.device("meta"):
        model = YoNoSplat(get_preset(preset))
    params = dict(model.named_parameters())
    weights = seeded_weights(sorted((n, tuple(p.shape)) for n, p in params.items()))
    state = {k: weights.get(k) for k in model.state_dict()}
    state["backbone.image_mean"] = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    state["backbone.image_std"] = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    model.load_state_dict(state, strict=True, assign=True)
    return model.eval()


@pytest.fixture(scope="module")
def official_model():
    return seeded_model()


@pytest.mark.parametrize("mode", ["calibrated", "uncalibrated"])
def test_matches_the_official_implementation(official_model, mode):
    ref = np.load(FIXTURE)
    images = torch.rand(1, 3, 3, 224, 224, generator=torch.Generator().manual_seed(int(ref["images_seed"])))
    K = torch.from_numpy(ref["K"]).expand(1, 3, 3, 3) if mode == "calibrated" else None
    with torch.no_grad():
        out = official_model(images, K)
        gaussians = to_world(out, out.c2w)
    index = torch.from_numpy(ref["index"])
    ours = {
        "means": gaussians.means[0, index], "covariances": gaussians.covariances[0, index],
        "opacities": gaussians.opacities[0, index], "sh": gaussians.sh[0, index],
        "c2w": out.c2w[0], "focal": out.focal.reshape(-1, 2),
    }
    for name, value in ours.items():
        assert _relative(value.numpy(), ref[f"{mode}/{name}"]) < 1e-3, name
