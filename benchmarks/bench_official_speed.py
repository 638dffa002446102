"""Forward time of the full-size (`official`) network on this machine, fp32 against bf16
autocast, 224x224 -- a quick companion to bench_model.py for an otherwise idle machine.

    .venv/bin/python benchmarks/bench_official_speed.py [--views 3] [--repeats 2]

Weights are random (timing does not depend on their values). Writes
benchmarks/results/official_speed.json and .md.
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
    with torch.device("meta"):
        model = YoNoSplat(get_preset("official"))
    model = model.to_empty(device="cpu")
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 0.02)
        model.backbone.image_mean.copy_(torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        model.backbone.image_std.copy_(torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))
    return model.eval()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    model = build()
    images = torch.rand(1, args.views, 3, 224, 224)
    rows = {}
    for label, dtype in (("fp32", None), ("bf16 autocast", torch.bfloat16)):
        with torch.no_grad():
            model(images, autocast_dtype=dtype)  # warm-up
            times = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                model(images, autocast_dtype=dtype)
                times.append(time.perf_counter() - start)
        rows[label] = {"seconds": times, "best": min(times)}
    document = {"views": args.views, "size": "224x224", "threads": torch.get_num_threads(),
                "load_average_after": os.getloadavg(), "cpu": platform.processor() or platform.machine(),
                "official_fp32_reference_s": OFFICIAL_FP32_SECONDS_3_VIEWS, "rows": rows}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "official_speed.json").write_text(json.dumps(document, indent=2))
    lines = [f"# Full-size network, {args.views} views at 224x224, CPU ({torch.get_num_threads()} threads)", "",
             "| precision | best of runs (s) | all runs (s) | vs the official code in fp32 (14.0 s, 3 views) |",
             "|---|---|---|---|"]
    for label, row in rows.items():
        ratio = OFFICIAL_FP32_SECONDS_3_VIEWS / row["best"] if args.views == 3 else float("nan")
        lines.append(f"| {label} | {row['best']:.2f} | {', '.join(f'{t:.2f}' for t in row['seconds'])} | {ratio:.2f}x |")
    lines += ["", f"Load average after the run: {', '.join(f'{v:.2f}' for v in os.getloadavg())}."]
    (RESULTS / "official_speed.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
