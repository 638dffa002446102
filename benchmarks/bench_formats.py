"""Read and write speed and file size of each splat format, 1M Gaussians of SH degree 3.

Run:  .venv/bin/python benchmarks/bench_formats.py [--count 1000000] [--repeats 3]
Writes benchmarks/results/formats.{json,md}. Times are the median of the repeats.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "backend"))

from yonosplat.io.formats import read_splats, write_splats  # noqa: E402
from yonosplat.io.ply import GaussianScene  # noqa: E402

sys.path.insert(0, str(REPO / "benchmarks"))
from bench_model import cpu_name  # noqa: E402

# Issue 15's targets for 1M SH-3 splats: (write, read) seconds at most.
TARGETS = {".compressed.ply": (1.0, 1.0), ".spz": (2.0, 1.0)}


def scene(count: int) -> GaussianScene:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(count, 4))
    sh = rng.normal(size=(count, 16, 3)) * 0.05
    sh[:, 0] = rng.normal(size=(count, 3)) * 0.8
    return GaussianScene(means=rng.uniform(-5, 5, (count, 3)).astype(np.float32),
                         scales=rng.uniform(0.002, 0.05, (count, 3)).astype(np.float32),
                         rotations=(q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32),
                         opacities=rng.uniform(0.02, 0.98, count).astype(np.float32), sh=sh.astype(np.float32))


def median_time(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--count", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    cloud = scene(args.count)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for extension in (".ply", ".compressed.ply", ".spz", ".splat"):
            path = Path(tmp) / f"scene{extension}"
            write_s = median_time(lambda: write_splats(path, cloud), args.repeats)
            read_s = median_time(lambda: read_splats(path), args.repeats)
            rows.append({"format": extension, "write_s": write_s, "read_s": read_s,
                         "bytes": path.stat().st_size})
    ply_bytes = rows[0]["bytes"]
    for row in rows:
        row["size_vs_ply"] = row["bytes"] / ply_bytes
    result = {"count": args.count, "sh_degree": 3, "repeats": args.repeats, "load_average": os.getloadavg(),
              "cpus": os.cpu_count(), "cpu": cpu_name(), "rows": rows}
    out = REPO / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "formats.json").write_text(json.dumps(result, indent=1))
    lines = [f"# Splat formats: {args.count:,} Gaussians, SH degree 3", "",
             f"Median of {args.repeats} runs on {os.cpu_count()} cores ({result['cpu']}), load average "
             f"{result['load_average'][0]:.2f} at the end. Written by `benchmarks/bench_formats.py`. .splat keeps no "
             "SH (it writes the base colour). Targets are issue 15's.",
             "", "| Format | Write (s) | Read (s) | Target write / read (s) | Size (MiB) | Size vs PLY |",
             "|---|---|---|---|---|---|"]
    for row in rows:
        target = "{:.0f} / {:.0f}".format(*TARGETS[row["format"]]) if row["format"] in TARGETS else "-"
        lines.append(f"| {row['format']} | {row['write_s']:.2f} | {row['read_s']:.2f} | {target} | "
                     f"{row['bytes'] / 2**20:.1f} | {row['size_vs_ply']:.2f} |")
    (out / "formats.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
