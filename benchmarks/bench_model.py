"""Benchmark the YoNoSplat network: speed, peak memory, achieved FLOP/s, fp32 against bf16.

    .venv/bin/python benchmarks/bench_model.py                          # 2 8 32 100 views, fp32 and bf16
    .venv/bin/python benchmarks/bench_model.py --views 2 8 --dtypes fp32 bf16
    .venv/bin/python benchmarks/bench_model.py --views 32 --dtypes bf16 --timeout 900

The `official` preset (random weights, seeded) runs on the CPU at 224x224 on the bundled
sample photos (repeated for more views). Each configuration runs in a FRESH subprocess so
that its peak resident memory (VmHWM of /proc/self/status, reset after the model is built
and warmed up) belongs to that configuration alone; tracemalloc and getrusage miss or mix
torch's allocations. FLOPs are counted once per configuration with
torch.utils.flop_counter.FlopCounterMode on fake tensors (no arithmetic is done), with a
formula added for CPU attention, which the counter does not know.

When both fp32 and bf16 ran for a view count listed in --psnr-views, the two results are
rendered and compared (PSNR of bf16 renders against fp32 renders) in two ways:
  * both scenes from the fp32-predicted cameras: a novel view shared by the two scenes,
    so the small differences in predicted poses show as misplaced Gaussians;
  * each scene from its own predicted cameras: what a user of each result sees at its
    input views (the Gaussians move with the poses that placed them).
bf16 means the `--dtype bf16` mode: matmul weights stored in bf16.

Results merge into benchmarks/results/model.json (keyed by preset, size, views, dtype) and
benchmarks/results/model.md is rewritten from it, after every configuration.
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

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "backend"))

from yonosplat.io.atomic import atomic_write  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
SAMPLES = ROOT / "backend" / "yonosplat" / "assets" / "samples" / "scene"
GIB = 1024**3
# Measured on these machines with the official implementation (FACTS.md / issue 2).
OFFICIAL_FP32_3_VIEWS_S = 14.0
OFFICIAL_3_VIEWS_GFLOP = 2333.0


# --------------------------------------------------------------------------- helpers (any process)


def proc_status_bytes(field: str) -> int | None:
    """A memory field of /proc/self/status (e.g. VmHWM, VmRSS) in bytes; None off Linux."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def reset_peak_rss() -> bool:
    """Reset VmHWM to the current RSS (Linux: write 5 to clear_refs), so a later peak is ours."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2))
    return float("inf") if mse == 0 else -10.0 * np.log10(mse)


# --------------------------------------------------------------------------- worker: one configuration


def bench_images(views: int, width: int, height: int) -> np.ndarray:
    """(V, 3, H, W) float32: the bundled sample photos cropped to the model size, cycled."""
    from yonosplat.io.images import collect_inputs, load_images
    from yonosplat.model.inputs import prepare_views

    if SAMPLES.is_dir():
        arrays, _ = load_images(collect_inputs([SAMPLES]))
    else:  # a checkout without the samples: seeded smooth random images
        rng = np.random.default_rng(0)
        arrays = [noise_image(rng, width, height) for _ in range(6)]
    pixels = prepare_views(arrays, size=(width, height)).pixels
    return pixels[np.arange(views) % len(pixels)]


def noise_image(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    coarse = rng.random((height // 8 + 1, width // 8 + 1, 3))
    return (np.kron(coarse, np.ones((8, 8, 1)))[:height, :width] * 255).astype(np.uint8)


def count_flops(model, views: int, height: int, width: int, autocast_dtype, head_chunk) -> int:
    """FLOPs of one forward pass, counted on fake tensors (shapes only, no arithmetic)."""
    import torch
    from torch._subclasses.fake_tensor import FakeTensorMode
    from torch.utils import flop_counter

    def attention_flops(query, key, value, *args, out_shape=None, **kwargs):
        return flop_counter.sdpa_flop_count(query, key, value)

    # On the CPU, scaled_dot_product_attention runs this kernel, which has no formula built in.
    cpu_attention = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: attention_flops}
    with FakeTensorMode(allow_non_fake_inputs=True):
        images = torch.rand(1, views, 3, height, width)
        with torch.inference_mode(), flop_counter.FlopCounterMode(display=False, custom_mapping=cpu_attention) as counter:
            model(images, autocast_dtype=autocast_dtype, head_chunk=head_chunk)
    return int(counter.get_total_flops())


def make_splats_visible(model) -> None:
    """Give an untrained network trained-like splat sizes and opacities.

    With random weights every splat is about 0.7 mm wide at opacity 0.5, so renders are
    nearly black and agree whatever the precision. Shifting the biases of the Gaussian
    head's output layer (opacity logit +2, raw scale +10: about 1 cm, opacity 0.9) makes
    the render comparison mean something; the cost of the forward pass is unchanged.
    """
    import torch

    per_channel = model.cfg.head_patch_size**2  # pixel_shuffle: channel c owns a block of patch^2 outputs
    bias = model.gaussian_head.proj.bias
    with torch.no_grad():
        bias[0:per_channel] += 2.0  # opacity logit
        bias[per_channel : 4 * per_channel] += 10.0  # the three raw scales


def run_config(config: dict) -> dict:
    """Build the network, warm up, time `repeats` forward passes, measure memory and FLOPs."""
    import torch

    torch.set_num_threads(config["threads"])
    from yonosplat.model import YoNoSplat, get_preset, to_world

    views, width, height = config["views"], config["width"], config["height"]
    autocast_dtype = {"fp32": None, "bf16": torch.bfloat16}[config["dtype"]]
    torch.manual_seed(0)
    started = time.perf_counter()
    if config["checkpoint"]:
        from yonosplat.api import load_model

        model = load_model(config["checkpoint"], device="cpu").eval()
    else:
        model = YoNoSplat(get_preset(config["preset"])).eval()
        make_splats_visible(model)
    if autocast_dtype is not None:  # the bf16 mode of `--dtype bf16` / load_model(dtype="bf16")
        model.store_matmul_weights(autocast_dtype)
    build_s = time.perf_counter() - started
    parameters = sum(p.numel() for p in model.parameters())
    images = torch.from_numpy(bench_images(views, width, height))[None]

    with torch.inference_mode():
        model(images[:, : min(views, 2)], autocast_dtype=autocast_dtype)  # warm-up: kernel selection, lazy init
        model_rss = proc_status_bytes("VmRSS")
        peak_was_reset = reset_peak_rss()
        times, cpu_times = [], []
        for _ in range(config["repeats"]):
            started, cpu_started = time.perf_counter(), time.process_time()
            out = model(images, autocast_dtype=autocast_dtype, head_chunk=config["head_chunk"])
            times.append(time.perf_counter() - started)
            cpu_times.append(time.process_time() - cpu_started)
        peak_rss = proc_status_bytes("VmHWM")

        if config.get("save_to"):
            gaussians = to_world(out, out.c2w)
            np.savez(
                config["save_to"],
                means=gaussians.means[0].float().numpy(),
                covariances=gaussians.covariances[0].float().numpy(),
                opacities=gaussians.opacities[0].float().numpy(),
                sh=gaussians.sh[0].float().numpy(),
                c2w=out.c2w[0].double().numpy(),
                focal=out.focal[0].double().numpy(),
            )
    flops = count_flops(model, views, height, width, autocast_dtype, config["head_chunk"])
    best = min(times)
    return {
        **{k: config[k] for k in ("preset", "views", "dtype", "width", "height", "threads", "repeats", "head_chunk",
                                  "checkpoint")},
        "splat_biases_shifted": not config["checkpoint"],
        "parameters": parameters,
        "build_s": round(build_s, 2),
        "seconds": [round(t, 3) for t in times],
        "best_s": round(best, 3),
        "cpu_s_of_best": round(cpu_times[times.index(best)], 3),  # CPU time of all threads in that pass
        "s_per_view": round(best / views, 4),
        "gflop": round(flops / 1e9, 1),
        "gflop_per_s": round(flops / 1e9 / best, 1),
        "peak_rss_gib": round(peak_rss / GIB, 3) if peak_rss else None,
        "model_rss_gib": round(model_rss / GIB, 3) if model_rss else None,
        "peak_is_forward_only": peak_was_reset,
        "load_average_1min_at_start": round(os.getloadavg()[0], 2),
        "torch": torch.__version__,
    }


def compare_renders(config: dict) -> dict:
    """PSNR of bf16 renders against fp32 renders, both from the fp32-predicted cameras."""
    import torch

    torch.set_num_threads(config["threads"])
    from yonosplat.core.geometry import invert_rigid
    from yonosplat.render import rasterize

    fp32, bf16 = np.load(config["fp32"]), np.load(config["bf16"])
    cameras = min(config["cameras"], len(fp32["c2w"]))
    viewmats = invert_rigid(torch.from_numpy(fp32["c2w"][:cameras]).float())
    # A fixed pinhole (fx = width, centred): an untrained network's predicted focal can be 0.
    width, height = config["width"], config["height"]
    ks = torch.tensor([[width, 0.0, width / 2], [0.0, width, height / 2], [0.0, 0.0, 1.0]]).expand(cameras, 3, 3)
    def render(result, viewmats):
        colors, alphas, _ = rasterize(
            torch.from_numpy(result["means"]), None, None, torch.from_numpy(result["opacities"]),
            torch.from_numpy(result["sh"]), viewmats, ks, config["width"], config["height"], sh_degree=0,
            covars=torch.from_numpy(result["covariances"]),
        )
        return colors.numpy(), float(alphas.mean())

    renders, coverage = {}, {}
    for name, result in (("fp32", fp32), ("bf16", bf16)):
        renders[name], coverage[name] = render(result, viewmats)
    bf16_own, _ = render(bf16, invert_rigid(torch.from_numpy(bf16["c2w"][:cameras]).float()))
    per_view = [psnr(renders["bf16"][i], renders["fp32"][i]) for i in range(cameras)]
    per_view_own = [psnr(bf16_own[i], renders["fp32"][i]) for i in range(cameras)]
    # With random weights the splats can be tiny and the renders nearly black, which makes
    # any two renders agree; the PSNR of the fp32 render against black shows that floor.
    against_black = [psnr(renders["fp32"][i], np.zeros_like(renders["fp32"][i])) for i in range(cameras)]
    focal_scale = max(float(np.abs(fp32["focal"]).max()), 1e-12)
    translation_error = np.abs(bf16["c2w"][:, :3, 3] - fp32["c2w"][:, :3, 3]).max()
    rotation_cos = (np.trace(np.swapaxes(bf16["c2w"][:, :3, :3], 1, 2) @ fp32["c2w"][:, :3, :3], axis1=1, axis2=2) - 1) / 2
    return {
        "views": config["views"],
        "cameras_rendered": cameras,
        "psnr_bf16_vs_fp32_db": [round(p, 2) for p in per_view],
        "psnr_mean_db": round(float(np.mean(per_view)), 2),
        "psnr_min_db": round(float(np.min(per_view)), 2),
        "psnr_own_cameras_db": [round(p, 2) for p in per_view_own],
        "psnr_own_cameras_mean_db": round(float(np.mean(per_view_own)), 2),
        "psnr_own_cameras_min_db": round(float(np.min(per_view_own)), 2),
        "max_pose_rotation_diff_deg": round(float(np.degrees(np.arccos(np.clip(rotation_cos, -1, 1))).max()), 4),
        "max_pose_translation_diff": float(f"{translation_error:.3g}"),
        "psnr_fp32_vs_black_db": round(float(np.mean(against_black)), 2),
        "mean_alpha_fp32": round(coverage["fp32"], 4),
        "mean_alpha_bf16": round(coverage["bf16"], 4),
        "max_focal_diff_rel_to_largest": float(f"{np.abs(bf16['focal'] - fp32['focal']).max() / focal_scale:.3g}"),
        "max_focal_fp32": float(f"{np.abs(fp32['focal']).max():.3g}"),
        "median_mean_position_diff": float(f"{np.median(np.linalg.norm(bf16['means'] - fp32['means'], axis=1)):.3g}"),
    }


# --------------------------------------------------------------------------- parent: run, merge, report


def run_in_subprocess(task: str, config: dict, timeout: float | None) -> dict:
    """Run one task in a fresh interpreter; its last stdout line is the JSON result."""
    command = [sys.executable, __file__, "--run-task", task, json.dumps(config)]
    completed = subprocess.run(command, stdout=subprocess.PIPE, text=True, timeout=timeout, check=False)
    if completed.returncode != 0:
        raise RuntimeError(f"{task} {config.get('views')} views {config.get('dtype', '')} failed (exit {completed.returncode})")
    return json.loads(completed.stdout.strip().splitlines()[-1])


def load_results(path: Path) -> dict:
    if path.exists():
        return json.loads(path.read_text())
    return {"runs": [], "render_comparisons": []}


def merge(entries: list[dict], new: dict, key_fields: tuple[str, ...]) -> list[dict]:
    key = tuple(new.get(k) for k in key_fields)
    kept = [e for e in entries if tuple(e.get(k) for k in key_fields) != key]
    return sorted(kept + [new], key=lambda e: tuple(str(e.get(k)).zfill(8) for k in key_fields))


DEFAULT_VIEWS = [2, 8, 32, 100]  # 3 views, against the authors' code: bench_official_speed.py
RUN_KEY = ("preset", "width", "height", "views", "dtype")
COMPARE_KEY = ("preset", "width", "height", "views")


def write_results(results: dict, stem: Path) -> None:
    with atomic_write(stem.with_suffix(".json"), "w") as handle:
        json.dump(results, handle, indent=2)
    with atomic_write(stem.with_suffix(".md"), "w") as handle:
        handle.write(markdown(results))


def per_cpu_second(run: dict) -> str:
    """GFLOP per CPU-second of the timed pass: less distorted than wall time when the machine is shared."""
    cpu = run.get("cpu_s_of_best")
    return f"{run['gflop'] / cpu:.1f}" if cpu else "?"


def markdown(results: dict) -> str:
    machine = results.get("machine", {})
    lines = [
        "# Network benchmark (`benchmarks/bench_model.py`)",
        "",
        f"Machine: {machine.get('cpu', '?')}, {machine.get('cores', '?')} cores, torch {machine.get('torch', '?')}. "
        "Random seeded weights (unless a checkpoint is named), with the Gaussian head's output biases shifted "
        "to trained-like splat sizes (see make_splats_visible); inputs are the bundled sample photos. Peak RSS is VmHWM of a fresh process per "
        "row, reset after the model is built (so it is the resident model plus the forward pass). "
        "FLOPs from torch's FlopCounterMode plus CPU attention. The machine is shared: the load average at the "
        "start of each row says how busy it was.",
        "",
        "| preset | size | views | dtype | forward s | CPU s | s/view | GFLOP | GFLOP/s | GFLOP per CPU s | peak RSS GiB "
        "| model RSS GiB | load |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for run in results.get("runs", []):
        lines.append(
            f"| {run['preset']} | {run['width']}x{run['height']} | {run['views']} | {run['dtype']} | {run['best_s']} | "
            f"{run.get('cpu_s_of_best')} | "
            f"{run['s_per_view']} | {run['gflop']} | {run['gflop_per_s']} | {per_cpu_second(run)} | {run['peak_rss_gib']} | "
            f"{run['model_rss_gib']} | {run['load_average_1min_at_start']} |"
        )
    three = {r["dtype"]: r for r in results.get("runs", []) if r["views"] == 3 and r["preset"] == "official"}
    if three:
        lines += ["", f"Official implementation, same machine type, fp32, 3 views: {OFFICIAL_FP32_3_VIEWS_S} s "
                  f"({OFFICIAL_3_VIEWS_GFLOP:.0f} GFLOP)."]
        for dtype, run in sorted(three.items()):
            lines.append(f"- ours {dtype}, 3 views: {run['best_s']} s = {OFFICIAL_FP32_3_VIEWS_S / run['best_s']:.2f}x "
                         f"the official fp32 speed, {run['gflop']} GFLOP counted, load average "
                         f"{run['load_average_1min_at_start']}")
        official_per_cpu_s = OFFICIAL_3_VIEWS_GFLOP / (2 * OFFICIAL_FP32_3_VIEWS_S)
        lines.append(f"- the official figure is from an idle machine (2 threads busy: about "
                     f"{official_per_cpu_s:.0f} GFLOP per CPU second); wall times from a loaded machine "
                     "(load average well above the 2 cores) are not comparable with it.")
    if not three:
        lines += ["", "The 3-view comparison with the authors' implementation is in official_speed.md "
                      "(benchmarks/bench_official_speed.py)."]
    comparisons = results.get("render_comparisons", [])
    if comparisons:
        lines += ["", "## bf16 against fp32 (pinhole fx = width)", "",
                  "Shared cameras: both scenes rendered from the fp32-predicted poses. Own cameras: each "
                  "scene from its own predicted poses.", "",
                  "| preset | views | cameras | shared: PSNR mean dB | shared: min dB | own: mean dB | own: min dB | "
                  "fp32 vs black dB | mean alpha | pose rot diff deg | focal diff (rel.) | median centre diff |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for c in comparisons:
            lines.append(f"| {c['preset']} | {c['views']} | {c['cameras_rendered']} | {c['psnr_mean_db']} | "
                         f"{c['psnr_min_db']} | {c.get('psnr_own_cameras_mean_db', '-')} | "
                         f"{c.get('psnr_own_cameras_min_db', '-')} | {c['psnr_fp32_vs_black_db']} | {c['mean_alpha_fp32']} | "
                         f"{c['max_pose_rotation_diff_deg']} | {c['max_focal_diff_rel_to_largest']} | "
                         f"{c['median_mean_position_diff']} |")
    present = {(r["views"], r["dtype"]) for r in results.get("runs", []) if r["preset"] == "official"}
    missing = [f"{v} views {d}" for v in DEFAULT_VIEWS for d in ("fp32", "bf16") if (v, d) not in present]
    lines += ["", "Failed: " + (", ".join(results.get("failed", [])) or "none"),
              "", "Not run yet (official preset): " + (", ".join(missing) or "none"), ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--views", type=int, nargs="+", default=DEFAULT_VIEWS)
    parser.add_argument("--dtypes", nargs="+", choices=["fp32", "bf16"], default=["fp32", "bf16"])
    parser.add_argument("--preset", default="official")
    parser.add_argument("--checkpoint", default=None, help="trained weights (default: random weights of --preset)")
    parser.add_argument("--width", type=int, default=224)
    parser.add_argument("--height", type=int, default=224)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--repeats", type=int, default=None, help="timed passes (default: 2 up to 8 views, else 1)")
    parser.add_argument("--head-chunk", type=int, default=None, help="views per pass of the pixel heads")
    parser.add_argument("--psnr-views", type=int, nargs="*", default=[2, 8], help="view counts to compare renders")
    parser.add_argument("--psnr-cameras", type=int, default=4, help="cameras rendered per comparison")
    parser.add_argument("--timeout", type=float, default=None, help="seconds per configuration")
    parser.add_argument("--out", type=Path, default=RESULTS / "model", help="results stem (.json and .md)")
    parser.add_argument("--report-only", action="store_true", help="rewrite the .md from the .json and stop")
    parser.add_argument("--run-task", nargs=2, metavar=("TASK", "CONFIG"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.run_task:  # inside the fresh subprocess
        task, config = args.run_task[0], json.loads(args.run_task[1])
        result = {"run": run_config, "compare": compare_renders}[task](config)
        print(json.dumps(result), flush=True)
        return 0

    results = load_results(args.out.with_suffix(".json"))
    if args.report_only:
        write_results(results, args.out)
        return 0
    from tqdm import tqdm
    import torch

    results["machine"] = {"cpu": cpu_name(), "cores": os.cpu_count(), "torch": torch.__version__,
                          "python": platform.python_version()}
    failed = set(results.get("failed", []))
    with tempfile.TemporaryDirectory(prefix="bench_model_") as scratch:
        configs = [(views, dtype) for views in args.views for dtype in args.dtypes]
        saved: dict[tuple[int, str], str] = {}
        for views, dtype in tqdm(configs, desc="configurations", unit="config"):
            label = f"{args.preset} {views} views {dtype}"
            tqdm.write(f"running {label} ...")
            save_to = str(Path(scratch) / f"{views}_{dtype}.npz") if views in args.psnr_views else None
            config = {"preset": args.preset, "views": views, "dtype": dtype, "width": args.width,
                      "height": args.height, "threads": args.threads, "head_chunk": args.head_chunk,
                      "checkpoint": args.checkpoint,
                      "repeats": args.repeats or (2 if views <= 8 else 1), "save_to": save_to}
            try:
                run = run_in_subprocess("run", config, args.timeout)
            except (RuntimeError, subprocess.TimeoutExpired) as exc:
                tqdm.write(f"  {label}: {exc}")
                failed.add(f"{label} ({type(exc).__name__})")
                results["failed"] = sorted(failed)
                write_results(results, args.out)
                continue
            failed = {f for f in failed if not f.startswith(label + " (")}
            tqdm.write(f"  {run['best_s']} s, {run['s_per_view']} s/view, {run['gflop_per_s']} GFLOP/s, "
                       f"peak {run['peak_rss_gib']} GiB")
            results["runs"] = merge(results["runs"], run, RUN_KEY)
            if save_to:
                saved[(views, dtype)] = save_to
            if views in args.psnr_views and {(views, "fp32"), (views, "bf16")} <= saved.keys():
                comparison = run_in_subprocess("compare", {
                    "views": views, "width": args.width, "height": args.height, "threads": args.threads,
                    "cameras": args.psnr_cameras, "fp32": saved[(views, "fp32")], "bf16": saved[(views, "bf16")],
                }, args.timeout)
                comparison.update(preset=args.preset, width=args.width, height=args.height)
                tqdm.write(f"  bf16 vs fp32 renders: {comparison['psnr_mean_db']} dB mean")
                results["render_comparisons"] = merge(results["render_comparisons"], comparison, COMPARE_KEY)
            results["failed"] = sorted(failed)
            write_results(results, args.out)
    print(f"wrote {args.out.with_suffix('.json')} and {args.out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
