"""Training throughput of `yonosplat train`'s step (forward, target renders, losses,
backward, AdamW) on this machine, bf16 autocast against fp32.

    .venv/bin/python benchmarks/train_throughput.py [--preset tiny] [--size 224] [--views 5]

Uses one synthetic batch (random images, cameras on a circle looking at the origin); the
work per step does not depend on image content except through the number of Gaussian
fragments, so the numbers are a fair guide for real data. Writes
benchmarks/results/train_throughput.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from pathlib import Path

import torch

from yonosplat.model.config import get_preset
from yonosplat.model.network import YoNoSplat
from yonosplat.train.objective import compute_step
from yonosplat.train.optim import build_optimizer


def look_at_origin(angle: float, radius: float = 2.0) -> torch.Tensor:
    """OpenCV c2w of a camera on a horizontal circle, looking at the origin."""
    centre = torch.tensor([radius * math.sin(angle), 0.0, -radius * math.cos(angle)])
    forward = -centre / centre.norm()
    down = torch.tensor([0.0, 1.0, 0.0])
    right = torch.linalg.cross(down, forward)
    c2w = torch.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, torch.linalg.cross(forward, right), forward, centre
    return c2w


def synthetic_batch(views: int, targets: int, size: int) -> dict:
    from yonosplat.core.geometry import normalize_poses

    angles = torch.linspace(-0.4, 0.4, views + targets)
    c2w = torch.stack([look_at_origin(float(a)) for a in angles])
    context_idx = list(range(0, views + targets, 1))[:views]
    target_idx = [i for i in range(views + targets) if i not in context_idx]
    normalised, scale = normalize_poses(c2w[context_idx])
    rel_targets = torch.linalg.inv(c2w[context_idx][0]) @ c2w[target_idx]
    rel_targets[:, :3, 3] /= scale
    K = torch.tensor([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]])
    g = torch.Generator().manual_seed(0)

    def views_of(poses):
        n = len(poses)
        return {"image": torch.rand(1, n, 3, size, size, generator=g), "extrinsics": poses[None],
                "intrinsics": K.expand(1, n, 3, 3).clone()}

    return {"context": views_of(normalised), "target": views_of(rel_targets)}


def time_steps(preset: str, dtype: torch.dtype | None, batch: dict, steps: int, warmup: int) -> dict:
    """Mean wall time of full steps, and of the network forward alone (the part autocast speeds up)."""
    torch.manual_seed(0)
    model = YoNoSplat(get_preset(preset))
    optimizer = build_optimizer(model, 2e-4, 0.1, 0.05)
    times, forward_times = [], []
    for i in range(warmup + steps):
        start = time.perf_counter()
        result = compute_step(model, batch, use_gt_poses=True, autocast_dtype=dtype)
        optimizer.zero_grad(set_to_none=True)
        result.loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.5)
        optimizer.step()
        middle = time.perf_counter()
        with torch.no_grad():
            model(batch["context"]["image"], batch["context"]["intrinsics"], autocast_dtype=dtype)
        if i >= warmup:
            times.append(middle - start)
            forward_times.append(time.perf_counter() - middle)
    mean = sum(times) / len(times)
    return {"seconds_per_step": mean, "steps_per_second": 1 / mean, "min_seconds": min(times),
            "max_seconds": max(times), "timed_steps": len(times),
            "network_forward_seconds": sum(forward_times) / len(forward_times)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--views", type=int, default=5)
    parser.add_argument("--targets", type=int, default=4)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--tag", default="", help="suffix of the result file name, e.g. 112")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "train_throughput.json"))
    args = parser.parse_args()
    if args.tag and args.out.endswith("train_throughput.json"):
        args.out = args.out.replace("train_throughput.json", f"train_throughput_{args.tag}.json")
    if args.threads:
        torch.set_num_threads(args.threads)

    batch = synthetic_batch(args.views, args.targets, args.size)
    results = {}
    for name, dtype in (("fp32", None), ("bf16", torch.bfloat16)):
        results[name] = time_steps(args.preset, dtype, batch, args.steps, args.warmup)
        print(f"{name}: {results[name]['steps_per_second']:.3f} steps/s ({results[name]['seconds_per_step']:.2f} s/step)", flush=True)
    record = {
        "what": "one training step: forward, render targets, losses, backward, AdamW",
        "preset": args.preset, "image_size": args.size, "context_views": args.views, "targets": args.targets,
        "batch_size": 1, "results": results, "bf16_speedup": results["fp32"]["seconds_per_step"] / results["bf16"]["seconds_per_step"],
        "torch": torch.__version__, "threads": torch.get_num_threads(), "cpu": platform.processor() or platform.machine(),
        "load_average_at_end": os.getloadavg(),
    }
    from yonosplat.io.atomic import atomic_write

    with atomic_write(args.out, "w") as handle:
        json.dump(record, handle, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
