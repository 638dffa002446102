"""Forward time of the full-size (`official`) network on this machine, 224x224: fp32, bf16
autocast of the fp32 weights, and the bf16 mode (`--dtype bf16`: weights stored in bf16) --
a quick companion to bench_model.py for an otherwise idle machine.

    .venv/bin/python benchmarks/bench_official_speed.py [--views 3] [--repeats 2] [--official-s 17.81]

Weights are random, with trained-like statistics (see build()). The ratios are against the
authors' implementation in fp32 on 3 views: FACTS.md's 14.0 s (13.7-17.5 s measured on
these machines), and --official-s when it was measured alongside (same machine, same
inputs). Writes benchmarks/results/official_speed.json and .md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import torch

from yonosplat.model import YoNoSplat, get_preset

RESULTS = Path(__file__).parent / "results"
OFFICIAL_FP32_SECONDS_3_VIEWS = 14.0  # the authors' code on this machine type (FACTS.md: 13.7-17.5 s)


def build() -> YoNoSplat:
    """The full-size network with random weights of trained-like statistics: norm weights near
    1, layer scales near 0.1, matrices scaled by 1/sqrt(fan-in). (A blanket N(0, 0.02) for
    everything, norms included, shrinks activations towards zero and made the bf16 path up to
    a third slower here, which is not how trained weights behave.)"""
    with torch.device("meta"):
        model = YoNoSplat(get_preset("official"))
    model = model.to_empty(device="cpu")
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("gamma"):
                p.copy_(0.1 + 0.05 * torch.rand(p.shape, generator=gen))
            elif "norm" in name and name.endswith("weight"):
                p.copy_(1 + 0.1 * torch.randn(p.shape, generator=gen))
            elif p.dim() == 1:
                p.copy_(0.02 * torch.randn(p.shape, generator=gen))
            else:
                p.copy_(torch.randn(p.shape, generator=gen) / p[0].numel() ** 0.5)
        model.backbone.image_mean.copy_(torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        model.backbone.image_std.copy_(torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))
    return model.eval()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--official-s", type=float, default=None,
                        help="the authors' code's fp32 time for 3 views, measured alongside on this machine")
    args = parser.parse_args()
    model = build()
    images = torch.rand(1, args.views, 3, 224, 224)
    rows = {}
    for label, dtype in (("fp32", None), ("bf16 autocast of fp32 weights", torch.bfloat16),
                         ("bf16 mode (--dtype bf16: bf16 weights)", torch.bfloat16)):
        if label.startswith("bf16 mode"):
            model.store_matmul_weights(torch.bfloat16)
        with torch.no_grad():
            model(images, autocast_dtype=dtype)  # warm-up
            times = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                model(images, autocast_dtype=dtype)
                times.append(time.perf_counter() - start)
        rows[label] = {"seconds": times, "best": min(times)}
    references = {"FACTS.md": OFFICIAL_FP32_SECONDS_3_VIEWS}
    if args.official_s:
        references["measured alongside"] = args.official_s
    document = {"views": args.views, "size": "224x224", "threads": torch.get_num_threads(),
                "load_average_after": os.getloadavg(), "cpu": platform.processor() or platform.machine(),
                "official_fp32_reference_s": references, "rows": rows}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "official_speed.json").write_text(json.dumps(document, indent=2))
    heads = " | ".join(f"x vs the authors' fp32 ({name}: {seconds} s)" for name, seconds in references.items())
    lines = [f"# Full-size network, {args.views} views at 224x224, CPU ({torch.get_num_threads()} threads)", "",
             f"| precision | best of runs (s) | all runs (s) | {heads} |",
             "|---|---|---|" + "---|" * len(references)]
    for label, row in rows.items():
        ratios = " | ".join(f"{seconds / row['best']:.2f}x" if args.views == 3 else "-" for seconds in references.values())
        lines.append(f"| {label} | {row['best']:.2f} | {', '.join(f'{t:.2f}' for t in row['seconds'])} | {ratios} |")
    lines += ["", f"Load average after the run: {', '.join(f'{v:.2f}' for v in os.getloadavg())}."]
    if args.official_s:
        lines += ["", f"'Measured alongside': the authors' code (lksrz/YoNoSplat at 8bbbfa8, fp32, 2 threads) timed "
                      f"on this machine in the same session with the same weights and inputs, alternating with ours "
                      f"(best of 2: {args.official_s} s). That harness needs the authors' checkout and is not part "
                      f"of this repository."]
    (RESULTS / "official_speed.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
