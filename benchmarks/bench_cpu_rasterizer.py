"""The compiled CPU rasterizer (backend="numba") against the PyTorch one, side by side.

    .venv/bin/yonosplat demo --out /tmp/bench_demo                  # once: the reconstruction
    flock /tmp/yonosplat-bench.lock .venv/bin/python benchmarks/bench_cpu_rasterizer.py

(flock: another benchmark on the machine at the same time would skew both.) Writes
benchmarks/results/cpu_rasterizer.json and .md. Cases, each with both backends in this run:
  * the demo's reconstruction seen from its own cameras, one camera per call and colours
    only (render_mode "RGB") as `yonosplat render` does: forward, and forward+backward;
  * 50k and 300k random Gaussians at 224x224 (bench_render.py's scene), the same two.
Forward+backward: loss = sum(image * fixed random weights), gradients with respect to
means, scales, rotations, opacities and SH. Each case also records how far numba's images
and gradients are from torch's. The first-call time of the numba path is measured in fresh
processes: with an empty compile cache (the JIT compile) and with the cache it filled.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
sys.path.insert(0, str(HERE))
from bench_model import cpu_name as cpu_model  # noqa: E402
from bench_render import frustum_scene, timed  # noqa: E402

from yonosplat.core import GaussianScene  # noqa: E402
from yonosplat.io.cameras import cameras_of, read_transforms  # noqa: E402
from yonosplat.io.ply import read_ply  # noqa: E402
from yonosplat.render import render  # noqa: E402

BACKENDS = ("torch", "numba")
PARAMS = ("means", "scales", "rotations", "opacities", "sh")


def frames_case(name: str, scene: GaussianScene, cameras, repeats: int) -> dict:
    """Render every camera, one call each; forward, then forward+backward; both backends."""
    weights = [torch.rand(1, int(h), int(w), 3, generator=torch.Generator().manual_seed(i))
               for i, (w, h) in enumerate(cameras.sizes)]

    def forward(backend):
        with torch.no_grad():
            return [render(scene, cameras[i], backend=backend, render_mode="RGB").colors for i in range(len(cameras))]

    def forward_backward(backend):
        params = {k: getattr(scene, k).detach().clone().requires_grad_(True) for k in PARAMS}
        trainable = GaussianScene(**params)
        for i in range(len(cameras)):
            (render(trainable, cameras[i], backend=backend, render_mode="RGB").colors * weights[i]).sum().backward()
        return {k: v.grad for k, v in params.items()}

    row = {"case": name, "gaussians": scene.num_gaussians, "cameras": len(cameras),
           "size": [int(v) for v in cameras.sizes[0]]}
    images, grads = {}, {}
    for backend in BACKENDS:
        forward(backend)  # warm-up: the numba path's first call loads its compiled code
        row[f"{backend}_forward_s"] = timed(lambda: forward(backend), repeats)
        row[f"{backend}_forward_backward_s"] = timed(lambda: forward_backward(backend), repeats)
        images[backend], grads[backend] = forward(backend), forward_backward(backend)
        print(name, backend, row[f"{backend}_forward_s"], row[f"{backend}_forward_backward_s"], flush=True)
    row["max_pixel_difference"] = max(float((a - b).abs().max()) for a, b in zip(images["torch"], images["numba"]))
    row["gradient_relative_difference"] = {
        k: float((grads["numba"][k] - grads["torch"][k]).norm() / grads["torch"][k].norm().clamp_min(1e-30))
        for k in PARAMS}
    return row


def demo_case(demo: Path, repeats: int) -> dict:
    scene = read_ply(demo / "gaussians.ply").to_torch("cpu")
    cameras = cameras_of(read_transforms(demo / "transforms.json"))
    return frames_case("demo reconstruction", scene, cameras, repeats)


def random_case(n: int, size: int, repeats: int) -> dict:
    from yonosplat.core import Cameras

    means, quats, scales, opacities, sh = frustum_scene(n, focal=size)
    scene = GaussianScene(means=means, scales=scales, rotations=quats, opacities=opacities, sh=sh)
    K = np.array([[[size, 0, size / 2], [0, size, size / 2], [0, 0, 1.0]]], np.float32)
    cameras = Cameras(np.eye(4, dtype=np.float32)[None], K, np.array([[size, size]]))
    return frames_case(f"{n // 1000}k random", scene, cameras, repeats)


FIRST_CALL = """
import time, torch
start = time.perf_counter()
from yonosplat.render import rasterize
means = torch.randn(500, 3) * 0.3 + torch.tensor([0.0, 0.0, 3.0])
args = [means.requires_grad_(True), torch.nn.functional.normalize(torch.randn(500, 4), dim=1),
        torch.full((500, 3), 0.05), torch.full((500,), 0.5), torch.rand(500, 1, 3)]
K = torch.tensor([[[40.0, 0, 20.0], [0, 40.0, 20.0], [0, 0, 1]]])
colours, _, _ = rasterize(*args, torch.eye(4)[None], K, 40, 40, sh_degree=0, backend="numba")
colours.sum().backward()
print(time.perf_counter() - start)
"""


def first_call_seconds() -> dict:
    """Import + first forward+backward of the numba path in fresh processes."""
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        run = [sys.executable, "-c", FIRST_CALL]
        cold = float(subprocess.run(run, env=env, check=True, capture_output=True, text=True).stdout.split()[-1])
        warm = float(subprocess.run(run, env=env, check=True, capture_output=True, text=True).stdout.split()[-1])
    return {"compile_s": cold, "cached_s": warm}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demo", type=Path, default=Path("/tmp/bench_demo"),
                        help="output folder of `yonosplat demo` (gaussians.ply, transforms.json)")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many runs per timing")
    args = parser.parse_args()
    if not (args.demo / "gaussians.ply").is_file():
        print(f"no {args.demo / 'gaussians.ply'}: run `yonosplat demo --out {args.demo}` first")
        return 2
    import numba

    results = {"machine": {
        "cpu": cpu_model(), "platform": platform.platform(), "python": sys.version.split()[0],
        "torch": torch.__version__, "numba": numba.__version__, "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(), "load_average_before": os.getloadavg()}, "repeats": args.repeats}
    results["first_call"] = first_call_seconds()
    print(results["first_call"], flush=True)
    results["cases"] = [demo_case(args.demo, args.repeats)]
    results["machine"]["numba_threading_layer"] = numba.threading_layer()  # known once a parallel kernel ran
    results["cases"] += [random_case(n, 224, args.repeats) for n in (50_000, 300_000)]
    results["machine"]["load_average_after"] = os.getloadavg()
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "cpu_rasterizer.json").write_text(json.dumps(results, indent=2))
    (RESULTS / "cpu_rasterizer.md").write_text(to_markdown(results))
    print((RESULTS / "cpu_rasterizer.md").read_text())
    return 0


def to_markdown(r: dict) -> str:
    m, first = r["machine"], r["first_call"]
    lines = [
        "# Compiled CPU rasterizer (numba) against the PyTorch rasterizer", "",
        f"{m['cpu']}, {m['cpu_count']} CPUs, {m['torch_threads']} torch threads (numba uses as many, "
        f"threading layer {m['numba_threading_layer']}); {m['platform']}, Python {m['python']}, torch {m['torch']}, "
        f"numba {m['numba']}. Load average before {m['load_average_before'][0]:.1f}, after "
        f"{m['load_average_after'][0]:.1f} (a shared machine: higher load means slower numbers).", "",
        f"First numba call in a new process (import, then forward+backward of a small scene): "
        f"{first['compile_s']:.1f} s with an empty cache (the JIT compile), {first['cached_s']:.1f} s once "
        f"the compiled code is cached. Not included below.", "",
        f"Each frame is one `render()` call, as `yonosplat render` makes them; times are the best of "
        f"{r['repeats']} runs, for all frames together. Forward+backward: loss = sum(image * fixed random "
        "weights), gradients for means, scales, rotations, opacities and SH.", "",
        "| case | pass | torch (s) | numba (s) | speed-up |", "|---|---|---|---|---|",
    ]
    for c in r["cases"]:
        label = f"{c['case']}: {c['gaussians']:,} Gaussians, {c['cameras']} x {c['size'][0]}x{c['size'][1]}"
        for key, name in (("forward_s", "forward"), ("forward_backward_s", "forward+backward")):
            t, n = c[f"torch_{key}"], c[f"numba_{key}"]
            lines.append(f"| {label} | {name} | {t:.2f} | {n:.2f} | {t / n:.1f}x |")
    lines += ["", "How far numba is from torch in the same run: the largest difference of any pixel "
              "(colour in [0, 1]), and per gradient ||g_numba - g_torch|| / ||g_torch||.", "",
              "| case | max pixel difference | " + " | ".join(PARAMS) + " |", "|---|---|" + "---|" * len(PARAMS)]
    for c in r["cases"]:
        g = c["gradient_relative_difference"]
        lines.append(f"| {c['case']} | {c['max_pixel_difference']:.1e} | "
                     + " | ".join(f"{g[k]:.1e}" for k in PARAMS) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
