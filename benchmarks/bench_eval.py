"""Benchmark the evaluation pieces on this machine.

Measures:
- SSIM and PSNR: our batched torch versions against scikit-image's per-image loop,
  on 224x224 images (the networks' resolution), and their largest disagreement;
- LPIPS (VGG16 trunk) forward time at 224x224; the trunk is a file in torchvision's
  layout with random values, since the real one cannot be downloaded here -- the
  time does not depend on the values;
- one Adam step of target-pose alignment and of post-optimisation on a reconstruction
  of the tiny random network from 2 views at 224x224 (about 100k Gaussians);
- a whole `run_evaluation` scene (2 context views, 1 target) with a few alignment steps.

Run:  .venv/bin/python benchmarks/bench_eval.py [--steps 3]
Writes benchmarks/results/eval.json and eval.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

RESULTS = Path(__file__).resolve().parent / "results"


def timed(fn, repeat: int = 3) -> float:
    """Best of ``repeat`` wall-clock runs (the machine is shared; the best is the least disturbed)."""
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def bench_image_metrics(results: dict) -> None:
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    from yonosplat.evaluation.metrics import psnr, ssim

    rng = np.random.default_rng(0)
    a = rng.random((8, 3, 224, 224)).astype(np.float32)
    b = np.clip(a + 0.1 * rng.standard_normal(a.shape), 0, 1).astype(np.float32)
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)
    ours = ssim(ta, tb).double().numpy()
    ref = np.array([structural_similarity(x, y, win_size=11, gaussian_weights=True, sigma=1.5, data_range=1.0,
                                          channel_axis=0) for x, y in zip(a, b)])
    results["ssim"] = {
        "images": 8, "size": "224x224",
        "torch_s_per_image": timed(lambda: ssim(ta, tb)) / 8,
        "skimage_s_per_image": timed(lambda: [structural_similarity(x, y, win_size=11, gaussian_weights=True,
                                                                    data_range=1.0, channel_axis=0)
                                              for x, y in zip(a, b)], repeat=1) / 8,
        "max_abs_difference_vs_skimage": float(np.abs(ours - ref).max()),
    }
    results["psnr"] = {
        "torch_s_per_image": timed(lambda: psnr(ta, tb)) / 8,
        "max_abs_difference_vs_skimage_db": float(np.abs(psnr(ta, tb).double().numpy() - np.array(
            [peak_signal_noise_ratio(y, x, data_range=1.0) for x, y in zip(a, b)])).max()),
    }


def bench_lpips(results: dict, folder: Path) -> None:
    from yonosplat.evaluation import lpips as lpips_module

    trunk = folder / lpips_module.VGG16_FILE
    torch.save(lpips_module.VGG16Features().state_dict(), trunk)
    start = time.perf_counter()
    status = lpips_module.load_lpips(vgg_path=trunk)
    load_s = time.perf_counter() - start
    x, y = torch.rand(4, 3, 224, 224), torch.rand(4, 3, 224, 224)
    with torch.no_grad():
        forward = timed(lambda: status.model(x, y), repeat=2)
    results["lpips"] = {"load_s": load_s, "batch": 4, "size": "224x224", "forward_s_per_image": forward / 4,
                        "note": "trunk with random values (timing only)"}


def bench_refinement(results: dict, steps: int) -> None:
    from yonosplat import load_model, reconstruct
    from yonosplat.evaluation.align import align_target_poses
    from yonosplat.refine import post_optimize

    model = load_model(preset="tiny", device="cpu")
    rng = np.random.default_rng(1)
    images = [(rng.random((224, 224, 3)) * 255).astype(np.uint8) for _ in range(2)]
    K = np.array([[200.0, 0, 112], [0, 200.0, 112], [0, 0, 1]])
    c2w = np.tile(np.eye(4), (2, 1, 1))
    c2w[1, 0, 3] = 0.3
    start = time.perf_counter()
    recon = reconstruct(model, images, intrinsics=[K, K], c2w=c2w)
    network_s = time.perf_counter() - start
    target = torch.from_numpy(recon.images[:1])
    Km = torch.from_numpy(recon.model_intrinsics[:1]).float()
    pose = torch.tensor(recon.c2w[:1], dtype=torch.float32)
    align_target_poses(recon.scene, pose, Km, target, steps=1)  # warm-up: loads the compiled rasterizer
    aligned = align_target_poses(recon.scene, pose, Km, target, steps=steps)
    optimised = post_optimize(recon.scene, torch.tensor(recon.c2w, dtype=torch.float32),
                              torch.from_numpy(recon.model_intrinsics).float(), recon.images, steps=steps)
    results["refinement"] = {
        "gaussians": recon.num_gaussians, "size": "224x224", "reconstruct_s": network_s,
        "align_s_per_step": aligned.seconds / (steps + 1),  # steps + the final loss evaluation
        "align_100_steps_estimate_s": 101 * aligned.seconds / (steps + 1),
        "post_opt_s_per_step_2_views": optimised.seconds / (steps + 1),
        "post_opt_200_steps_estimate_s": 201 * optimised.seconds / (steps + 1),
        "steps_measured": steps,
    }


def bench_scene(results: dict, folder: Path, steps: int) -> None:
    from yonosplat import load_model
    from yonosplat.data import re10k
    from yonosplat.evaluation.novel_views import EvalSettings, run_evaluation

    rng = np.random.default_rng(2)
    frames = [(rng.random((180, 320, 3)) * 255).astype(np.uint8) for _ in range(3)]
    c2w = np.tile(np.eye(4), (3, 1, 1))
    c2w[:, 0, 3] = [0.0, 0.5, 1.0]
    K = np.tile(np.array([[0.8, 0, 0.5], [0, 1.4, 0.5], [0, 0, 1]]), (3, 1, 1))
    data = folder / "data"
    re10k.write_chunk(data / "000000.torch", [re10k.make_example("bench", frames, c2w, K)])
    re10k.write_index(data, {"bench": "000000.torch"})
    index = re10k.write_eval_index(folder / "index.json", {"bench": {"context": [0, 2], "target": [1]}})
    document = run_evaluation(load_model(preset="tiny", device="cpu"), data, index, folder / "out",
                              EvalSettings(align_steps=steps))
    results["eval_scene"] = {"align_steps": steps, "views": 2, "targets": 1, "frame_size": "320x180",
                             "timings": document["mean"]["timings"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3, help="refinement steps to time (per-step figures reported)")
    args = parser.parse_args()
    results = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch": torch.__version__,
                    "threads": torch.get_num_threads(), "load_average": os.getloadavg()},
    }
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        bench_image_metrics(results)
        bench_lpips(results, folder)
        bench_refinement(results, args.steps)
        bench_scene(results, folder, args.steps)
    from yonosplat.io.atomic import atomic_write

    with atomic_write(RESULTS / "eval.json", "w") as handle:
        json.dump(results, handle, indent=1)
    lines = ["# Evaluation benchmark", "", f"Machine: {results['machine']}", ""]
    for name, values in results.items():
        if name == "machine":
            continue
        lines.append(f"## {name}")
        lines += [f"- {key}: {value:.4g}" if isinstance(value, float) else f"- {key}: {value}" for key, value in values.items()]
        lines.append("")
    with atomic_write(RESULTS / "eval.md", "w") as handle:
        handle.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
