"""Speed of the renderer and the file formats (CPU).

    .venv/bin/python benchmarks/bench_render.py            # full run (a few minutes on 2 cores)
    .venv/bin/python benchmarks/bench_render.py --quick    # smaller sizes, for a smoke test

Writes benchmarks/results/render[.threadsN].json and .md. Measures:
  * the PyTorch rasterizer (backend="torch"; the compiled one is in bench_cpu_rasterizer.py)
    at 224x224, one camera, 50k and 300k Gaussians: forward, and forward+backward
    (gradients for means, scales, quats, opacities, SH);
  * PLY write and read of 1M Gaussians (SH degree 0 as YoNoSplat outputs, and degree 3);
  * frames per second of `yonosplat render`'s frame loop on a 1M-Gaussian PLY at 512x512
    (with the backend the command picks: "auto").

The scene imitates a feedforward prediction: Gaussians spread through the view frustum
at depths 2..5, each about one pixel across (scale = depth / focal), random orientation,
opacity uniform in [0.05, 0.95], SH degree 1. The machine's load average is recorded,
because timings on a shared machine are only comparable at similar load.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

RESULTS = Path(__file__).resolve().parent / "results"


def frustum_scene(n: int, focal: float, sh_degree: int = 1, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    z = 2 + 3 * torch.rand(n, generator=gen)
    xy = (torch.rand(n, 2, generator=gen) - 0.5) * z[:, None]
    means = torch.cat([xy, z[:, None]], dim=1)
    scales = z[:, None] / focal * torch.exp(0.3 * torch.randn(n, 3, generator=gen))
    quats = torch.randn(n, 4, generator=gen)
    quats = quats / quats.norm(dim=1, keepdim=True)
    opacities = 0.05 + 0.9 * torch.rand(n, generator=gen)
    sh = 0.3 * torch.randn(n, (sh_degree + 1) ** 2, 3, generator=gen)
    return means, quats, scales, opacities, sh


def timed(fn, repeats: int) -> float:
    """Best of ``repeats`` wall-clock seconds."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def bench_rasterize(n: int, size: int, repeats: int) -> dict:
    from yonosplat.render import rasterize

    means, quats, scales, opacities, sh = frustum_scene(n, focal=size)
    K = torch.tensor([[[float(size), 0, size / 2], [0, float(size), size / 2], [0, 0, 1]]])
    viewmat = torch.eye(4)[None]
    params = [t.clone().requires_grad_(True) for t in (means, quats, scales, opacities, sh)]

    def forward():
        with torch.no_grad():
            rasterize(means, quats, scales, opacities, sh, viewmat, K, size, size, sh_degree=1, backend="torch")

    def forward_backward():
        colours, alphas, depths = rasterize(*params, viewmat, K, size, size, sh_degree=1, backend="torch")
        (colours.mean() + alphas.mean() + 0.01 * depths.mean()).backward()

    forward()  # warm-up (first calls allocate)
    with torch.no_grad():
        _, alphas, _ = rasterize(means, quats, scales, opacities, sh, viewmat, K, size, size, sh_degree=1, backend="torch")
    return {
        "gaussians": n, "width": size, "height": size, "cameras": 1,
        "forward_s": timed(forward, repeats), "forward_backward_s": timed(forward_backward, repeats),
        "mean_alpha": float(alphas.mean()),
    }


def bench_ply(n: int, degree: int, repeats: int, folder: Path) -> dict:
    from yonosplat.core import GaussianScene
    from yonosplat.core.geometry import quat_to_matrix
    from yonosplat.io.ply import read_ply, write_ply

    rng = np.random.default_rng(0)
    means = rng.normal(size=(n, 3)).astype(np.float32)
    scales = np.exp(rng.normal(-4, 0.5, size=(n, 3))).astype(np.float32)
    quats = rng.normal(size=(n, 4)).astype(np.float32)
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    opacities = rng.uniform(0.05, 0.95, n).astype(np.float32)
    sh = rng.normal(size=(n, (degree + 1) ** 2, 3)).astype(np.float32)
    rs = quat_to_matrix(quats) * scales[:, None, :]
    covs = (rs @ np.swapaxes(rs, -1, -2)).astype(np.float32)
    path = folder / f"bench_{degree}.ply"
    arrays = dict(means=means, opacities=opacities, sh=sh)
    write_scale_rot = timed(lambda: write_ply(path, scales=scales, rotations=quats, **arrays), repeats)
    write_cov = timed(lambda: write_ply(path, covariances=covs, **arrays), repeats)
    # A scene (a Reconstruction's .scene): its covariances are derived, not written.
    scene = GaussianScene(means=means, scales=scales, rotations=quats, opacities=opacities, sh=sh)
    write_rec = timed(lambda: write_ply(path, scene), repeats)
    read = timed(lambda: read_ply(path), repeats)
    return {"gaussians": n, "sh_degree": degree, "file_mb": round(path.stat().st_size / 2**20, 1),
            "write_from_scales_rotations_s": write_scale_rot, "write_from_covariances_s": write_cov,
            "write_reconstruction_s": write_rec, "read_s": read}


def bench_render_command(n: int, size: int, frames: int, folder: Path) -> dict:
    from yonosplat.commands.render import render_frames
    from yonosplat.io.cameras import cameras_of, read_transforms, write_transforms
    from yonosplat.io.ply import read_ply, write_ply

    means, quats, scales, opacities, sh = frustum_scene(n, focal=size)
    write_ply(folder / "million.ply", means=means.numpy(), scales=scales.numpy(), rotations=quats.numpy(),
              opacities=opacities.numpy(), sh=sh.numpy())
    c2w = np.tile(np.eye(4), (frames, 1, 1))
    c2w[:, 0, 3] = np.linspace(-0.2, 0.2, frames)
    K = np.tile(np.array([[size, 0, size / 2], [0, size, size / 2], [0, 0, 1.0]]), (frames, 1, 1))
    write_transforms(folder / "transforms.json", c2w, K, np.tile([[size, size]], (frames, 1)),
                     [f"f{i}.png" for i in range(frames)])
    start = time.perf_counter()
    cloud = read_ply(folder / "million.ply")
    cams = cameras_of(read_transforms(folder / "transforms.json"))
    load_s = time.perf_counter() - start
    start = time.perf_counter()
    render_frames(cloud, cams, folder / "out", (0.0, 0.0, 0.0), torch.device("cpu"))
    seconds = time.perf_counter() - start
    return {"gaussians": n, "width": size, "height": size, "frames": frames, "load_s": load_s,
            "render_and_write_s": seconds, "frames_per_s": frames / seconds}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes (smoke test)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--frames", type=int, default=3, help="frames for the render-command measurement")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    scale = 0.05 if args.quick else 1.0
    results = {
        "machine": {"platform": platform.platform(), "python": sys.version.split()[0], "torch": torch.__version__,
                    "torch_threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
                    "load_average_before": os.getloadavg()},
        "rasterize": [], "ply": [], "render_command": None,
    }
    for n in (50_000, 300_000):
        results["rasterize"].append(bench_rasterize(int(n * scale), 224, args.repeats))
        print(results["rasterize"][-1], flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        for degree in (0, 3):
            results["ply"].append(bench_ply(int(1_000_000 * scale), degree, args.repeats, Path(tmp)))
            print(results["ply"][-1], flush=True)
        results["render_command"] = bench_render_command(int(1_000_000 * scale), 512, args.frames, Path(tmp))
        print(results["render_command"], flush=True)
    results["machine"]["load_average_after"] = os.getloadavg()
    name = ("render.quick" if args.quick else "render") + (f".threads{args.threads}" if args.threads else "")
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps(results, indent=2))
    (RESULTS / f"{name}.md").write_text(to_markdown(results))
    print(f"wrote {RESULTS / name}.json and .md")
    return 0


def to_markdown(r: dict) -> str:
    m = r["machine"]
    lines = [
        "# Renderer and file-format benchmark (CPU)", "",
        f"{m['platform']}, Python {m['python']}, torch {m['torch']}, {m['torch_threads']} torch threads, "
        f"{m['cpu_count']} CPUs; load average before {m['load_average_before'][0]:.1f}, "
        f"after {m['load_average_after'][0]:.1f} (a shared machine: higher load means slower numbers).", "",
        "## rasterize, 224x224, one camera (targets for 300k: forward < 1 s, forward+backward < 3 s)", "",
        "| Gaussians | forward (s) | forward+backward (s) | mean alpha |", "|---|---|---|---|",
    ]
    for row in r["rasterize"]:
        lines.append(f"| {row['gaussians']:,} | {row['forward_s']:.2f} | {row['forward_backward_s']:.2f} | "
                     f"{row['mean_alpha']:.3f} |")
    lines += ["", "## PLY, 1M Gaussians (target: read and write < 1 s each)", "",
              "| SH degree | file (MB) | write, scales+rotations (s) | write, covariances only (eigh) (s) | "
              "write, Reconstruction (covariances checked against its rotations) (s) | read (s) |",
              "|---|---|---|---|---|---|"]
    for row in r["ply"]:
        lines.append(f"| {row['sh_degree']} | {row['file_mb']} | {row['write_from_scales_rotations_s']:.2f} | "
                     f"{row['write_from_covariances_s']:.2f} | {row['write_reconstruction_s']:.2f} | "
                     f"{row['read_s']:.2f} |")
    c = r["render_command"]
    lines += ["", f"## yonosplat render frame loop: {c['gaussians']:,} Gaussians at {c['width']}x{c['height']}", "",
              f"{c['frames']} frames in {c['render_and_write_s']:.2f} s = **{c['frames_per_s']:.3f} frames/s** "
              f"(PLY + cameras load {c['load_s']:.2f} s, not included).", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
