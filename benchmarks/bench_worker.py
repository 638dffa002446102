"""Benchmark the worker process against running in process.

    .venv/bin/python benchmarks/bench_worker.py [--preset tiny] [--device cpu] [--repeats 5]

1. Overhead: the same 6 images reconstructed in process (yonosplat.reconstruct on the
   files) and through a `yonosplat worker` subprocess (WorkerClient sending the files'
   bytes), model load excluded (one warm-up run each). Target: under 10 % slower.
2. Transfer: a worker that hands back a prepared 1M-Gaussian Reconstruction, timed from
   the request to the Reconstruction in the client's hands. Target: under 1 s.

Results are merged into benchmarks/results/worker.json (keyed by case) and rewritten
as benchmarks/results/worker.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "backend"))

from yonosplat.io.atomic import atomic_write  # noqa: E402
from yonosplat.worker.client import WorkerClient  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
SAMPLES = ROOT / "backend" / "yonosplat" / "assets" / "samples" / "scene"


def six_images(folder: Path) -> list[Path]:
    """The bundled sample photos if present, else six generated JPEGs (640x480)."""
    bundled = sorted(SAMPLES.glob("*.jpg"))[:6]
    if len(bundled) == 6:
        return bundled
    from PIL import Image

    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:480, 0:640].astype(np.float32)
    paths = []
    for i in range(6):
        phase = rng.uniform(0, 6.3, 3)
        rgb = np.stack([0.5 + 0.4 * np.sin(x / 23 + y / 31 + p + i / 3) for p in phase], -1)
        path = folder / f"view{i}.jpg"
        Image.fromarray((rgb * 255).astype(np.uint8)).save(path, quality=92)
        paths.append(path)
    return paths


def timed(function, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return times


def process_cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of another process (Linux /proc), None elsewhere."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_overhead(preset: str | None, device: str, repeats: int, paths: list[Path]) -> dict:
    """In process and through a worker, alternating run by run so that load from other
    programs on the machine hits both alike."""
    import torch

    import yonosplat

    model = yonosplat.load_model(preset=preset, device=device)
    argv = [sys.executable, "-m", "yonosplat.worker", "--device", device]
    if preset:
        argv += ["--preset", preset]
    with WorkerClient(argv, timeout=120, start_timeout=300) as client:  # the handshake loads its model
        encoded = [(str(p), p.read_bytes()) for p in paths]  # what the add-on sends: the files' bytes
        in_process = lambda: yonosplat.reconstruct(model, [str(p) for p in paths])  # noqa: E731
        through_worker = lambda: client.reconstruct(encoded)  # noqa: E731
        recon = in_process()  # warm-up both
        through_worker()
        # Wall time is at the mercy of other programs on a shared machine; CPU time (this
        # process, plus the worker's for the worker runs) is not, so both are recorded.
        in_times, sub_times, in_cpu, sub_cpu = [], [], [], []
        for _ in range(repeats):
            cpu = time.process_time()
            in_times += timed(in_process, 1)
            in_cpu.append(time.process_time() - cpu)
            cpu, worker_cpu = time.process_time(), process_cpu_seconds(client.pid)
            sub_times += timed(through_worker, 1)
            if worker_cpu is not None:
                sub_cpu.append(time.process_time() - cpu + process_cpu_seconds(client.pid) - worker_cpu)
        info = client.info
    in_median, sub_median = statistics.median(in_times), statistics.median(sub_times)
    return {
        "model": info.get("model"),
        "device": info.get("device"),
        "torch": torch.__version__,
        "images": len(paths),
        "image_size": list(recon.image_sizes[0].tolist()),
        "gaussians": recon.num_gaussians,
        "repeats": repeats,
        "in_process_s": in_times,
        "worker_s": sub_times,
        "in_process_median_s": in_median,
        "worker_median_s": sub_median,
        "overhead_fraction": (sub_median - in_median) / in_median,
        "in_process_cpu_s": in_cpu,
        "worker_cpu_s": sub_cpu,
        "cpu_overhead_fraction": (
            (statistics.median(sub_cpu) - statistics.median(in_cpu)) / statistics.median(in_cpu) if sub_cpu else None
        ),
        "target_overhead_fraction": 0.10,
        "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None,
    }


# The stand-in worker for the transfer test: real protocol, a prepared result of N Gaussians.
_TRANSFER_WORKER = """
import sys
import numpy as np
from yonosplat.core import Cameras, GaussianScene
from yonosplat.reconstruction import Reconstruction
from yonosplat.worker import protocol as p
n, k, views = int(sys.argv[1]), int(sys.argv[2]), 6
rng = np.random.default_rng(0)
recon = Reconstruction(
    scene=GaussianScene(
        means=rng.normal(size=(n, 3)).astype(np.float32),
        scales=np.full((n, 3), 0.01, np.float32),
        rotations=np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
        opacities=rng.uniform(size=n).astype(np.float32),
        sh=rng.normal(size=(n, k, 3)).astype(np.float32),
    ),
    view_index=(np.arange(n) * views // n).astype(np.int32),
    cameras=Cameras.of_size(np.tile(np.eye(4, dtype=np.float32), (views, 1, 1)),
                            np.tile(np.eye(3, dtype=np.float32), (views, 1, 1)), 640, 480),
    predicted_focal=np.ones((views, 2), np.float32),
    model_intrinsics=np.tile(np.eye(3, dtype=np.float32), (views, 1, 1)),
    model_size=(224, 224),
    images=np.zeros((views, 224, 224, 3), np.uint8),
)
out, inp = sys.stdout.buffer, sys.stdin.buffer
p.write_message(out, p.Message(p.HELLO, {"protocol_version": p.PROTOCOL_VERSION}))
while True:
    request = p.read_message(inp)
    if request is None or request.type == p.SHUTDOWN:
        break
    if request.type == p.HANDSHAKE:
        p.write_message(out, p.Message(p.INFO, {"id": request.get("id"), "model": "transfer stand-in"}))
    else:
        p.write_message(out, p.reconstruction_to_message(recon, request.get("id")))
"""


def bench_transfer(gaussians: int, sh_coefficients: int, repeats: int) -> dict:
    with tempfile.TemporaryDirectory() as folder:
        script = Path(folder) / "transfer_worker.py"
        script.write_text(textwrap.dedent(_TRANSFER_WORKER))
        argv = [sys.executable, str(script), str(gaussians), str(sh_coefficients)]
        with WorkerClient(argv, timeout=60) as client:
            tiny_jpeg = [("x.jpg", b"\xff\xd8\xff")]
            recon = client.reconstruct(tiny_jpeg)  # warm-up: page in both processes
            times, cpu = [], []
            for _ in range(repeats):
                own, worker = time.process_time(), process_cpu_seconds(client.pid)
                times += timed(lambda: client.reconstruct(tiny_jpeg), 1)
                if worker is not None:
                    cpu.append(time.process_time() - own + process_cpu_seconds(client.pid) - worker)
    payload = sum(getattr(recon.scene, name).nbytes for name in ("means", "covariances", "scales", "rotations",
                                                                 "opacities", "sh"))
    payload += recon.view_index.nbytes + recon.images.nbytes
    median = statistics.median(times)
    return {
        "gaussians": recon.num_gaussians,
        "sh_coefficients": sh_coefficients,
        "payload_mb": payload / 1e6,
        "repeats": repeats,
        "seconds": times,
        "median_s": median,
        "throughput_mb_per_s": payload / 1e6 / median,
        "cpu_s_both_processes": cpu,
        "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None,
        "target_s": 1.0,
    }


def write_results(new: dict) -> None:
    json_path, md_path = RESULTS / "worker.json", RESULTS / "worker.md"
    results = json.loads(json_path.read_text()) if json_path.exists() else {}
    results.update(new)
    with atomic_write(json_path, "w") as handle:
        json.dump(results, handle, indent=2)
    lines = ["# Worker benchmark", "", "Written by `benchmarks/bench_worker.py`; medians of the repeats.", ""]
    for name, entry in sorted(results.items()):
        machine = entry.get("machine", "")
        if "overhead_fraction" in entry:
            lines.append(
                f"- **{name}** ({machine}): {entry['images']} images, model `{entry['model']}` on {entry['device']}, "
                f"{entry['gaussians']:,} Gaussians: in process {entry['in_process_median_s']:.3f} s, through the "
                f"worker {entry['worker_median_s']:.3f} s, wall-time overhead **{100 * entry['overhead_fraction']:+.1f} %**"
                + (
                    f", CPU-time overhead (both processes) **{100 * entry['cpu_overhead_fraction']:+.1f} %**"
                    if entry.get("cpu_overhead_fraction") is not None
                    else ""
                )
                + f" (target < 10 %; load average during the run {entry.get('load_average')})."
            )
        else:
            lines.append(
                f"- **{name}** ({machine}): {entry['gaussians']:,} Gaussians, {entry['sh_coefficients']} SH "
                f"coefficients, {entry['payload_mb']:.0f} MB: **{entry['median_s']:.3f} s** worker to client "
                f"({entry['throughput_mb_per_s']:.0f} MB/s; target < 1 s), CPU time of both processes "
                f"{statistics.median(entry.get('cpu_s_both_processes') or [float('nan')]):.3f} s "
                f"(load average {entry.get('load_average')})."
            )
    with atomic_write(md_path, "w") as handle:
        handle.write("\n".join(lines) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny", help="model preset for the overhead case ('' = default model)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--skip-overhead", action="store_true")
    parser.add_argument("--skip-transfer", action="store_true")
    parser.add_argument("--tag", default="", help="suffix for the result keys, e.g. the machine")
    args = parser.parse_args()
    machine = f"{platform.node()}, {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs"
    new = {}
    if not args.skip_transfer:
        # 1M Gaussians at SH degree 0 (the model's output) and 3; and 6 views x 224 x 224,
        # the size of the overhead case's result, to compare with its run time.
        for count, k, name in ((1_000_000, 1, "transfer_1M_sh1"), (1_000_000, 16, "transfer_1M_sh16"),
                               (6 * 224 * 224, 1, "transfer_6_views_224")):
            entry = bench_transfer(count, k, args.repeats)
            entry["machine"] = machine
            new[f"{name}{args.tag}"] = entry
            print(json.dumps(entry, indent=1))
    if not args.skip_overhead:
        with tempfile.TemporaryDirectory() as folder:
            entry = bench_overhead(args.preset or None, args.device, args.repeats, six_images(Path(folder)))
        entry["machine"] = machine
        new[f"overhead_6_images_{args.preset or 'default'}_{args.device}{args.tag}"] = entry
        print(json.dumps(entry, indent=1))
    write_results(new)


if __name__ == "__main__":
    main()
