"""Forward time of the full-size (`official`) network: fp32, bf16 autocast of the fp32
weights, and the bf16 mode (`--dtype bf16`: weights stored in bf16), on the CPU or a GPU --
a quick companion to bench_model.py for an otherwise idle machine.

    .venv/bin/python benchmarks/bench_official_speed.py [--views 3] [--repeats 2] [--official-s 17.81]
    # the paper's timing on a GPU (tools/gpu_run.sh runs this; results into DIR):
    python benchmarks/bench_official_speed.py --device cuda --size 518x280 --views 2 8 32 100 \\
        --precisions bf16 --weights seeded --results DIR

Weights: `trained-like` (default) are random with trained-like statistics (see build());
`seeded` are the deterministic per-tensor weights of tests/test_official_parity.py, the
ones the parity and CUDA tests use. Inputs are seeded random images. The ratios are against
the authors' implementation in fp32 on 3 views at 224x224 on the CPU: FACTS.md's 14.0 s
(13.7-17.5 s measured on these machines), and --official-s when it was measured alongside
(same machine, same inputs). On CUDA each timing is synchronised, and the peak GPU memory
of each view count (torch.cuda.max_memory_allocated, the weights included) is recorded.
Writes official_speed.json and .md into --results (default benchmarks/results).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import torch

from yonosplat.model import YoNoSplat, get_preset

RESULTS = Path(__file__).parent / "results"
OFFICIAL_FP32_SECONDS_3_VIEWS = 14.0  # the authors' code on this machine type (FACTS.md: 13.7-17.5 s)
PRECISIONS = {"fp32": "fp32", "bf16-autocast": "bf16 autocast of fp32 weights",
              "bf16": "bf16 mode (--dtype bf16: bf16 weights)"}


def build(preset: str = "official") -> YoNoSplat:
    """The network with random weights of trained-like statistics: norm weights near
    1, layer scales near 0.1, matrices scaled by 1/sqrt(fan-in). (A blanket N(0, 0.02) for
    everything, norms included, shrinks activations towards zero and made the bf16 path up to
    a third slower here, which is not how trained weights behave.)"""
    with torch.device("meta"):
        model = YoNoSplat(get_preset(preset))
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


def build_seeded(preset: str = "official") -> YoNoSplat:
    """The network with tests/test_official_parity.py's seeded weights (keyed by tensor name)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    try:
        from test_official_parity import seeded_model
    finally:
        sys.path.pop(0)
    return seeded_model(preset)


def time_forward(model: YoNoSplat, images: torch.Tensor, dtype, repeats: int) -> dict:
    """Warm-up, then `repeats` timed forward passes; on CUDA synchronised, with the peak
    memory allocated during them (weights included)."""
    cuda = images.device.type == "cuda"

    def once() -> float:
        if cuda:
            torch.cuda.synchronize()
        start = time.perf_counter()
        model(images, autocast_dtype=dtype)
        if cuda:
            torch.cuda.synchronize()
        return time.perf_counter() - start

    with torch.no_grad():
        once()
        if cuda:
            torch.cuda.reset_peak_memory_stats()
        times = [once() for _ in range(repeats)]
    row = {"seconds": times, "best": min(times)}
    if cuda:
        row["peak_gpu_gib"] = torch.cuda.max_memory_allocated() / 2**30
    return row


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size {text!r}: give WIDTHxHEIGHT, e.g. 518x280") from None
    return width, height


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, nargs="+", default=[3])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--size", type=_size, default=(224, 224), metavar="WxH")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--precisions", nargs="+", choices=list(PRECISIONS), default=list(PRECISIONS))
    parser.add_argument("--weights", choices=["trained-like", "seeded"], default="trained-like")
    parser.add_argument("--preset", default="official", help="network size (tools/gpu_run.sh --dry-run: tiny)")
    parser.add_argument("--results", type=Path, default=RESULTS, help="folder for official_speed.json and .md")
    parser.add_argument("--official-s", type=float, default=None,
                        help="the authors' code's fp32 time for 3 views, measured alongside on this machine")
    args = parser.parse_args(argv)
    width, height = args.size
    device = torch.device(args.device)
    started = time.perf_counter()
    model = (build_seeded if args.weights == "seeded" else build)(args.preset)
    build_s = time.perf_counter() - started
    gen = torch.Generator().manual_seed(0)
    rows = []
    for key in args.precisions:  # fp32 first: the bf16 mode converts the weights for good
        if key == "bf16":
            model.store_matmul_weights(torch.bfloat16)
        model.to(device)
        dtype = None if key == "fp32" else torch.bfloat16
        for views in args.views:
            images = torch.rand(1, views, 3, height, width, generator=gen).to(device)
            row = {"precision": PRECISIONS[key], "views": views, **time_forward(model, images, dtype, args.repeats)}
            rows.append(row)
            print(json.dumps(row), flush=True)
            del images
            if device.type == "cuda":
                torch.cuda.empty_cache()
    paper = args.preset == "official" and (width, height) == (224, 224) and device.type == "cpu"
    references = {"FACTS.md": OFFICIAL_FP32_SECONDS_3_VIEWS} if paper else {}
    if args.official_s:
        references["measured alongside"] = args.official_s
    where = (torch.cuda.get_device_name(device) if device.type == "cuda"
             else f"CPU ({torch.get_num_threads()} threads)")
    document = {"preset": args.preset, "weights": args.weights, "size": f"{width}x{height}", "device": where,
                "threads": torch.get_num_threads(), "load_average_after": os.getloadavg(),
                "cpu": platform.processor() or platform.machine(), "torch": torch.__version__,
                "build_s": build_s, "official_fp32_reference_s": references, "rows": rows}
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / "official_speed.json").write_text(json.dumps(document, indent=2))
    name = "Full-size network" if args.preset == "official" else f"The {args.preset} network"
    views = ", ".join(map(str, args.views))
    heads = "".join(f" x vs the authors' fp32 ({name}: {seconds} s) |" for name, seconds in references.items())
    memory = device.type == "cuda"
    lines = [f"# {name}, {views} views at {width}x{height}, {where}", "",
             f"| precision | views | best of runs (s) | all runs (s) |{' peak GPU memory (GiB) |' if memory else ''}{heads}",
             "|---|---|---|---|" + "---|" * (memory + len(references))]
    for row in rows:
        ratios = "".join(f" {seconds / row['best']:.2f}x |" if row["views"] == 3 else " - |"
                         for seconds in references.values())
        peak = f" {row['peak_gpu_gib']:.2f} |" if memory else ""
        lines.append(f"| {row['precision']} | {row['views']} | {row['best']:.2f} | "
                     f"{', '.join(f'{t:.2f}' for t in row['seconds'])} |{peak}{ratios}")
    lines += ["", f"Weights: {args.weights} (built in {build_s:.1f} s). "
                  f"Load average after the run: {', '.join(f'{v:.2f}' for v in os.getloadavg())}."]
    if args.official_s:
        lines += ["", f"'Measured alongside': the authors' code (lksrz/YoNoSplat at 8bbbfa8, fp32, 2 threads) timed "
                      f"on this machine in the same session with the same weights and inputs, alternating with ours "
                      f"(best of 2: {args.official_s} s). That harness needs the authors' checkout and is not part "
                      f"of this repository."]
    (args.results / "official_speed.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
