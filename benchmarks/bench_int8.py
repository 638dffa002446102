"""int8 against fp32 on the full-size network on this CPU: speed, peak memory, agreement, and
where the fp32 time goes.

    flock /tmp/yonosplat-bench.lock .venv/bin/python benchmarks/bench_int8.py
    flock /tmp/yonosplat-bench.lock .venv/bin/python benchmarks/bench_int8.py --parts   # + which part costs accuracy
    .venv/bin/python benchmarks/bench_int8.py --preset small --out /tmp/int8_smoke   # a quick check of the script

The protocol of bench_model.py's bf16 rows (benchmarks/results/model.md), whose helpers it
imports: the `official` preset with seeded random weights and the Gaussian head's biases
shifted to trained-like splat sizes (make_splats_visible), the bundled sample photos at
224x224 (cycled to 8 views), 2 threads. int8 is `--dtype int8`: quantize_int8 applied to the
same weights. Each configuration (views x dtype) runs in a FRESH subprocess: one warm-up
pass on its first view (bench_model uses 2; one saves a minute here), then timed passes
(the median is reported), with VmHWM reset after the warm-up so the peak RSS is the
resident model plus the forward pass.

Agreement: each result is rendered at its OWN predicted cameras (a fixed pinhole fx = width,
as in model.md: an untrained focal can be near 0) with yonosplat.render.render and compared
with fp32's renders through yonosplat.evaluation.metrics.psnr; the predicted poses and focal
lengths are compared with fp32's directly. The bundled trained (compact) model is compared the
same way through load_model/reconstruct, since random weights lack trained activation outliers.

Profile: one fp32 3-view pass under torch.profiler (CPU), each op's self time attributed to
the nearest labelled module (attention projections, MLP, SDPA, output heads, other), with
FLOPs counted on fake tensors (as bench_model.count_flops, split by op) to give the achieved
GFLOP/s of each part against this CPU's FMA peak.

Writes benchmarks/results/int8.json and int8.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "backend"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_model import (GIB, bench_images, cpu_name, make_splats_visible, proc_status_bytes,  # noqa: E402
                         reset_peak_rss)
from yonosplat.io.atomic import atomic_write  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
VIEWS = (3, 8)
# Timed passes after the warm-up; fewer at 8 views keep the whole run under 10 minutes on 2 cores.
REPEATS = {3: 3, 8: 2}
THREADS = 2
# The bar for --dtype auto to pick int8 on a CPU (the issue's): this much faster than fp32 at
# every view count here, with renders this close to fp32's.
SPEEDUP_BAR = 1.5
PSNR_BAR_DB = 35.0


# --------------------------------------------------------------------------- one configuration (subprocess)


def build_model(preset: str, dtype: str):
    import torch

    from yonosplat.model import YoNoSplat, get_preset
    from yonosplat.model.quantize import quantize_int8

    torch.manual_seed(0)  # the weights of bench_model.py's rows
    model = YoNoSplat(get_preset(preset)).eval()
    make_splats_visible(model)
    started = time.perf_counter()
    if dtype == "int8":
        quantize_int8(model)
    return model, time.perf_counter() - started


def as_arrays(out) -> dict:
    """A forward pass's scene (world = the first camera's frame), poses and focal, as numpy."""
    from yonosplat.model import to_world

    scene = to_world(out, out.c2w)[0].to_numpy()
    return {**scene.arrays(), "c2w": out.c2w[0].double().numpy(), "focal": out.focal[0].double().numpy()}


def run_config(config: dict) -> dict:
    import torch

    torch.set_num_threads(config["threads"])
    views = config["views"]
    model, quantize_s = build_model(config["preset"], config["dtype"])
    images = torch.from_numpy(bench_images(views, 224, 224))[None]
    with torch.inference_mode():
        model(images[:, :1])  # warm-up: kernel selection, lazy initialisation
        model_rss = proc_status_bytes("VmRSS")
        peak_was_reset = reset_peak_rss()
        times, cpu_times = [], []
        for _ in range(config["repeats"]):
            started, cpu_started = time.perf_counter(), time.process_time()
            out = model(images)
            times.append(time.perf_counter() - started)
            cpu_times.append(time.process_time() - cpu_started)
        peak_rss = proc_status_bytes("VmHWM")
        np.savez(config["save_to"], **as_arrays(out))
        profile = profile_forward(model, images) if config.get("profile") else None
    median = statistics.median(times)
    return {
        **{k: config[k] for k in ("preset", "views", "dtype", "threads", "repeats")},
        "seconds": [round(t, 2) for t in times],
        "median_s": round(median, 2),
        "cpu_s": [round(t, 2) for t in cpu_times],
        "quantize_s": round(quantize_s, 2) if config["dtype"] == "int8" else None,
        "peak_rss_gib": round(peak_rss / GIB, 3) if peak_rss else None,
        "model_rss_gib": round(model_rss / GIB, 3) if model_rss else None,
        "peak_is_forward_only": peak_was_reset,
        "load_average_1min_at_start": config["load_average"],
        "load_average_1min_at_end": round(os.getloadavg()[0], 2),
        "profile": profile,
    }


# Labels of the profile, in the order the report lists them.
ATTENTION_MATMULS = "attention projections (qkv, proj)"
MLP_MATMULS = "MLP matmuls (fc1, fc2)"
SDPA = "attention core (scaled_dot_product_attention)"
HEADS = "heads and head projections"
OTHER = "other (norms, GELU, RoPE, residuals, patch embeddings, upsampling, ...)"


def module_labels(model) -> dict:
    """{module: profile label} for the modules whose time is attributed by name."""
    from yonosplat.model.layers import Block

    labels = {}
    for module in model.modules():
        if isinstance(module, Block):
            labels[module.attn.qkv] = labels[module.attn.proj] = ATTENTION_MATMULS
            labels[module.mlp.fc1] = labels[module.mlp.fc2] = MLP_MATMULS
    for head in (model.point_head, model.gaussian_head, model.camera_head, model.backbone.intrinsic_head):
        labels[head] = HEADS
    for decoder in (model.point_decoder, model.gaussian_decoder, model.camera_decoder):
        labels[decoder.projects] = labels[decoder.linear_out] = HEADS
    return labels


def profile_forward(model, images) -> dict:
    """Self CPU time of one forward pass by label, and FLOPs by kind, with achieved GFLOP/s."""
    import torch
    from torch.autograd.profiler import record_function
    from torch.profiler import ProfilerActivity, profile

    open_ranges, handles = [], []
    for module, label in module_labels(model).items():
        def enter(module, args, label=label):
            open_ranges.append(record_function(label).__enter__())

        def leave(module, args, output):
            open_ranges.pop().__exit__(None, None, None)

        handles += [module.register_forward_pre_hook(enter), module.register_forward_hook(leave)]
    try:
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            started = time.perf_counter()
            model(images)
            wall = time.perf_counter() - started
    finally:
        for handle in handles:
            handle.remove()

    label_names = {ATTENTION_MATMULS, MLP_MATMULS, HEADS}
    seconds = dict.fromkeys([ATTENTION_MATMULS, MLP_MATMULS, SDPA, HEADS, OTHER], 0.0)
    for event in prof.events():
        label, node = OTHER, event
        while node is not None:  # the nearest enclosing attention kernel or labelled module
            if "scaled_dot_product" in node.name:
                label = SDPA
                break
            if node.name in label_names:
                label = node.name
                break
            node = node.cpu_parent
        seconds[label] += event.self_cpu_time_total / 1e6
    flops = flops_by_kind(model, images)
    matmul_s = seconds[ATTENTION_MATMULS] + seconds[MLP_MATMULS] + seconds[HEADS]
    return {
        "wall_s": round(wall, 2),
        "self_cpu_s": {k: round(v, 2) for k, v in seconds.items()},
        "share": {k: round(v / sum(seconds.values()), 3) for k, v in seconds.items()},
        "gflop": {k: round(v / 1e9, 1) for k, v in flops.items()},
        "gflop_per_s": {
            "whole pass (all FLOPs / wall time)": round(sum(flops.values()) / 1e9 / wall, 1),
            "linear layers (their FLOPs / their time)": round(flops["linear"] / 1e9 / matmul_s, 1),
            "attention core": round(flops["attention"] / 1e9 / max(seconds[SDPA], 1e-9), 1),
        },
    }


def flops_by_kind(model, images) -> dict:
    """{"linear", "attention", "other"} FLOPs of one forward pass, counted on fake tensors
    (bench_model.count_flops gives only the total)."""
    import torch
    from torch._subclasses.fake_tensor import FakeTensorMode
    from torch.utils import flop_counter

    def attention_flops(query, key, value, *args, out_shape=None, **kwargs):
        return flop_counter.sdpa_flop_count(query, key, value)

    cpu_attention = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu
    with FakeTensorMode(allow_non_fake_inputs=True):
        fake = torch.rand(images.shape)
        with torch.inference_mode(), flop_counter.FlopCounterMode(
                display=False, custom_mapping={cpu_attention: attention_flops}) as counter:
            model(fake)
    counts = {str(op): n for op, n in counter.get_flop_counts()["Global"].items()}
    attention = sum(n for op, n in counts.items() if "scaled_dot_product" in op)
    linear = sum(n for op, n in counts.items() if op.split(".")[1] in ("addmm", "mm", "bmm"))
    return {"linear": linear, "attention": attention, "other": sum(counts.values()) - linear - attention}


# --------------------------------------------------------------------------- agreement with fp32


def pinhole(c2w: np.ndarray):
    from yonosplat.core.cameras import Cameras

    K = np.array([[224.0, 0, 112], [0, 224.0, 112], [0, 0, 1]])
    return Cameras(c2w, np.repeat(K[None], len(c2w), 0), np.full((len(c2w), 2), 224))


def compare(reference: dict, result: dict) -> dict:
    """Renders of ``result`` at its own cameras against ``reference``'s at its own; poses, focal."""
    import torch

    from yonosplat.core.scene import GaussianScene
    from yonosplat.evaluation.metrics import psnr
    from yonosplat.render import render

    def draw(saved):
        scene = GaussianScene(*(torch.from_numpy(saved[k]) for k in GaussianScene.PER_GAUSSIAN))
        return render(scene, pinhole(saved["c2w"])).colors.permute(0, 3, 1, 2)

    drawn = draw(reference)
    per_view = psnr(draw(result), drawn).tolist()
    black = psnr(drawn, torch.zeros_like(drawn)).tolist()  # the floor: how much is drawn
    a, b = result["c2w"], reference["c2w"]
    cos = (np.trace(np.swapaxes(a[:, :3, :3], 1, 2) @ b[:, :3, :3], axis1=1, axis2=2) - 1) / 2
    baseline = max(float(np.linalg.norm(b[:, :3, 3], axis=1).max()), 1e-12)
    translation = np.linalg.norm(a[:, :3, 3] - b[:, :3, 3], axis=1).max() / baseline
    focal = (np.abs(result["focal"] - reference["focal"]) / np.abs(reference["focal"]).clip(1e-6)).max()
    return {
        "psnr_own_cameras_db": [round(p, 2) for p in per_view],
        "psnr_mean_db": round(float(np.mean(per_view)), 2),
        "psnr_min_db": round(float(np.min(per_view)), 2),
        "psnr_reference_vs_black_db": round(float(np.mean(black)), 2),
        "max_rotation_diff_deg": round(float(np.degrees(np.arccos(np.clip(cos, -1, 1))).max()), 4),
        "max_translation_diff_rel_baseline": float(f"{translation:.3g}"),
        "max_focal_diff_rel": float(f"{focal:.3g}"),
        "focal_fp32_range": [float(f"{reference['focal'].min():.3g}"), float(f"{reference['focal'].max():.3g}")],
    }


def compare_trained(config: dict) -> list[dict]:
    """The bundled trained model through load_model/reconstruct: int8 against fp32."""
    import torch

    from yonosplat.api import DEFAULT_MODEL, load_model, reconstruct

    torch.set_num_threads(config["threads"])
    rows = []
    for views in VIEWS:
        images = (bench_images(views, 224, 224).transpose(0, 2, 3, 1) * 255).round().astype(np.uint8)
        saved = {}
        for dtype in ("fp32", "int8"):
            recon = reconstruct(load_model(DEFAULT_MODEL, device="cpu", dtype=dtype), list(images), prune_threshold=0)
            saved[dtype] = {**recon.scene.arrays(), "c2w": recon.c2w.astype(np.float64),
                            "focal": recon.predicted_focal.astype(np.float64) / 224}
        rows.append({"views": views, "model": "bundled default (trained, compact)",
                     **compare(saved["fp32"], saved["int8"])})
    return rows


def compare_parts(config: dict) -> list[dict]:
    """3 views: fp32 against int8 of one part of the network at a time, in one process (so
    the timings share one load). Which part costs the accuracy, and which gives the speed."""
    import copy

    import torch

    from yonosplat.model.quantize import quantize_int8

    torch.set_num_threads(config["threads"])
    model, _ = build_model(config["preset"], "fp32")
    images = torch.from_numpy(bench_images(3, 224, 224))[None]

    def run(network):
        with torch.inference_mode():
            network(images[:, :1])
            started, cpu_started = time.perf_counter(), time.process_time()
            out = network(images)
            seconds, cpu = time.perf_counter() - started, time.process_time() - cpu_started
        return as_arrays(out), seconds, cpu

    reference, seconds, cpu = run(model)
    rows = [{"int8 part": "none (fp32)", "s": round(seconds, 2), "cpu_s": round(cpu, 2)}]
    parts = {
        "encoder blocks": lambda m: [m.backbone.encoder],
        "decoder blocks": lambda m: [m.backbone.decoder],
        "head decoder blocks": lambda m: [m.point_decoder, m.gaussian_decoder, m.camera_decoder],
        "all blocks (--dtype int8)": lambda m: [m],
    }
    for name, roots in parts.items():
        network = copy.deepcopy(model)
        for root in roots(network):
            quantize_int8(root)
        result, seconds, cpu = run(network)
        rows.append({"int8 part": name, "s": round(seconds, 2), "cpu_s": round(cpu, 2), **compare(reference, result)})
        del network
    return rows


# --------------------------------------------------------------------------- this CPU's peak


def fma_peak() -> dict:
    """FP32 FMA peak = cores x GHz x FLOPs per cycle per core, from /proc/cpuinfo."""
    info = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    flags = set(info.get("flags", "").split())
    ghz = float(info.get("cpu MHz", "0")) / 1000
    # Two FMA pipes per core on every AVX2 core this code meets (Intel since Haswell, AMD since
    # Zen 2), each 8 fp32 lanes x 2 FLOPs; AVX-512 doubles the lanes (on cores with two 512-bit pipes).
    lanes = 16 if "avx512f" in flags else 8 if {"avx2", "fma"} <= flags else 4
    per_cycle = 2 * lanes * 2
    cores = os.cpu_count() or 1
    return {
        "cpu": info.get("model name", cpu_name()), "cpu_family": info.get("cpu family"), "model": info.get("model"),
        "flags": sorted(flags & {"avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8", "avx512_bf16"}),
        "ghz": round(ghz, 2), "cores": cores, "fp32_flops_per_cycle_per_core": per_cycle,
        "fp32_peak_gflop_per_s": round(cores * ghz * per_cycle, 1),
        "how": f"{cores} cores x {ghz:.2f} GHz (cpuinfo 'cpu MHz', no turbo known in this VM) x {per_cycle} "
               f"FLOPs/cycle (2 FMA pipes x {lanes} fp32 lanes x 2)",
    }


# --------------------------------------------------------------------------- parent


def run_in_subprocess(task: str, config: dict) -> dict | list:
    command = [sys.executable, __file__, "--run-task", task, json.dumps(config)]
    completed = subprocess.run(command, stdout=subprocess.PIPE, text=True, check=False)
    if completed.returncode != 0:
        raise RuntimeError(f"{task} {config} failed (exit {completed.returncode})")
    return json.loads(completed.stdout.strip().splitlines()[-1])


def verdict(results: dict) -> dict:
    runs = {(r["views"], r["dtype"]): r for r in results["runs"]}
    speedups = {str(v): round(runs[(v, "fp32")]["median_s"] / runs[(v, "int8")]["median_s"], 2) for v in VIEWS}
    cpu_speedups = {str(v): round(statistics.median(runs[(v, "fp32")]["cpu_s"]) /
                                  statistics.median(runs[(v, "int8")]["cpu_s"]), 2) for v in VIEWS}
    worst_psnr = min(c["psnr_min_db"] for c in results["comparisons"])
    fast = all(s >= SPEEDUP_BAR for s in speedups.values())
    close = worst_psnr >= PSNR_BAR_DB
    return {"speedup_wall": speedups, "speedup_cpu_time": cpu_speedups, "worst_psnr_db": worst_psnr,
            "meets_speed_bar": fast, "meets_psnr_bar": close, "meets_bar": fast and close}


def markdown(results: dict) -> str:
    machine, peak, v = results["machine"], results["peak"], results["verdict"]
    lines = [
        "# int8 against fp32, full-size network (`benchmarks/bench_int8.py`)", "",
        f"Machine: {peak['cpu']} (family {peak['cpu_family']} model {peak['model']}), {peak['cores']} cores, "
        f"flags {', '.join(peak['flags'])}; torch {machine['torch']}, {THREADS} threads. Preset `{results['preset']}`, "
        "224x224, seeded random weights with trained-like splat sizes (model.md's protocol), the bundled sample "
        "photos. Median of the timed passes after a warm-up pass, each configuration in a fresh process; "
        f"{REPEATS[3]} timed passes at 3 views, {REPEATS[8]} at 8 (to keep the run under 10 minutes). "
        f"Run under the benchmark lock; load average {results['load_average_start']} at the start and "
        f"{results['load_average_end']} at the end (1, 5, 15 min; this run's own 2 threads count about 2 of "
        "it, more means other work shared the cores), so CPU times are given beside the wall times.", "",
        "| views | dtype | median s | passes s | CPU s | quantise s | peak RSS GiB | model RSS GiB | load at start |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results["runs"]:
        lines.append(f"| {r['views']} | {r['dtype']} | {r['median_s']} | {', '.join(map(str, r['seconds']))} | "
                     f"{', '.join(map(str, r['cpu_s']))} | {r['quantize_s'] if r['quantize_s'] is not None else '-'} | "
                     f"{r['peak_rss_gib']} | {r['model_rss_gib']} | {r['load_average_1min_at_start']} |")
    lines += ["", "'quantise s' is what `load_model(dtype=\"int8\")` adds to loading (once per process; the worker "
              "keeps its model).", "",
              "## Agreement with fp32", "",
              "Each result rendered at its own predicted cameras (pinhole fx = width) against fp32's renders at "
              "fp32's cameras; PSNR from yonosplat.evaluation.metrics.psnr. Translation difference relative to "
              "the largest fp32 camera distance from view 0; focal difference relative to fp32's focal.", "",
              "| model | views | PSNR mean dB | PSNR min dB | fp32 vs black dB | rotation diff deg | translation diff (rel.) "
              "| focal diff (rel.) |", "|---|---|---|---|---|---|---|---|"]
    for c in results["comparisons"] + results.get("trained_comparisons", []):
        lines.append(f"| {c.get('model', results['preset'] + ' (random)')} | {c['views']} | {c['psnr_mean_db']} | "
                     f"{c['psnr_min_db']} | {c['psnr_reference_vs_black_db']} | {c['max_rotation_diff_deg']} | "
                     f"{c['max_translation_diff_rel_baseline']} | {c['max_focal_diff_rel']} |")
    prof = results["profile"]
    lines += ["", "## Where the fp32 time goes (3 views, one profiled pass)", "",
              f"Profiled pass: {prof['wall_s']} s wall. Self CPU time of each op, attributed to the nearest "
              "enclosing labelled module.", "",
              "| part | s | share |", "|---|---|---|"]
    for label, seconds in prof["self_cpu_s"].items():
        lines.append(f"| {label} | {seconds} | {prof['share'][label] * 100:.1f}% |")
    lines += ["", "FLOPs of the pass (fake-tensor count): " +
              ", ".join(f"{k} {g} GFLOP" for k, g in prof["gflop"].items()) + ".", "",
              f"FP32 FMA peak of this CPU: {peak['fp32_peak_gflop_per_s']} GFLOP/s = {peak['how']}. A core "
              "that boosts above the nominal clock has a higher real peak, so the shares below are upper "
              "bounds.", "",
              "| achieved | GFLOP/s | of peak |", "|---|---|---|"]
    fp32_3 = next(r for r in results["runs"] if r["views"] == 3 and r["dtype"] == "fp32")
    timed_rate = round(sum(prof["gflop"].values()) / fp32_3["median_s"], 1)
    rates = {f"median timed fp32 pass ({fp32_3['median_s']} s)": timed_rate,
             **{f"profiled pass: {label}": rate for label, rate in prof["gflop_per_s"].items()}}
    for label, rate in rates.items():
        lines.append(f"| {label} | {rate} | {rate / peak['fp32_peak_gflop_per_s'] * 100:.0f}% |")
    if results.get("parts"):
        lines += ["", "## Which part costs the accuracy (3 views, `--parts`, one process)", "",
                  f"Load average (1 min) {results.get('parts_load_average', '?')} at the start.", "",
                  "| int8 part | s | CPU s | PSNR mean dB | PSNR min dB | rotation diff deg | focal diff (rel.) |",
                  "|---|---|---|---|---|---|---|"]
        for row in results["parts"]:
            lines.append(f"| {row['int8 part']} | {row['s']} | {row['cpu_s']} | {row.get('psnr_mean_db', '-')} | "
                         f"{row.get('psnr_min_db', '-')} | {row.get('max_rotation_diff_deg', '-')} | "
                         f"{row.get('max_focal_diff_rel', '-')} |")
    speedups = ", ".join(f"{views} views {x}x" for views, x in v["speedup_wall"].items())
    cpu_speedups = ", ".join(f"{views} views {x}x" for views, x in v["speedup_cpu_time"].items())
    lines += ["", "## Verdict", "",
              f"Speed-up of int8 over fp32 (median wall time): {speedups}; by CPU time: {cpu_speedups}. "
              f"Worst per-view PSNR against fp32 (random full-size weights): {v['worst_psnr_db']} dB. "
              f"Bar for `--dtype auto`: >= {SPEEDUP_BAR}x at 3 and 8 views and >= {PSNR_BAR_DB} dB: "
              f"{'met' if v['meets_bar'] else 'not met'} (speed {'met' if v['meets_speed_bar'] else 'not met'}, "
              f"PSNR {'met' if v['meets_psnr_bar'] else 'not met'}).", ""]
    from yonosplat.precision import auto_dtype

    chosen, why = auto_dtype("cpu")
    lines += [f"`--dtype auto` on this CPU (precision.auto_dtype): {chosen} ({why}). It never picks int8: "
              "see docs/performance.md, 'int8'.", ""]
    return "\n".join(lines)


def write(results: dict, stem: Path) -> None:
    with atomic_write(stem.with_suffix(".json"), "w") as handle:
        json.dump(results, handle, indent=2)
    with atomic_write(stem.with_suffix(".md"), "w") as handle:
        handle.write(markdown(results))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="official")
    parser.add_argument("--out", type=Path, default=RESULTS / "int8", help="results stem (.json and .md)")
    parser.add_argument("--report-only", action="store_true", help="rewrite the .md from the .json and stop")
    parser.add_argument("--parts", action="store_true",
                        help="only the per-part diagnosis (about 5 minutes), merged into an existing .json")
    parser.add_argument("--run-task", nargs=2, metavar=("TASK", "CONFIG"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.run_task:  # inside a fresh subprocess
        task, config = args.run_task[0], json.loads(args.run_task[1])
        tasks = {"run": run_config, "trained": compare_trained, "parts": compare_parts}
        print(json.dumps(tasks[task](config)), flush=True)
        return 0
    if args.report_only or args.parts:
        results = json.loads(args.out.with_suffix(".json").read_text())
        if args.parts:
            results["parts_load_average"] = [round(x, 2) for x in os.getloadavg()]
            results["parts"] = run_in_subprocess("parts", {"preset": args.preset, "threads": THREADS})
        write(results, args.out)
        return 0

    import torch

    torch.set_num_threads(THREADS)
    started = time.perf_counter()
    results = {"preset": args.preset, "machine": {"torch": torch.__version__, "python": platform.python_version()},
               "peak": fma_peak(), "load_average_start": [round(x, 2) for x in os.getloadavg()],
               "runs": [], "comparisons": []}
    with tempfile.TemporaryDirectory(prefix="bench_int8_") as scratch:
        for views in VIEWS:
            saved = {}
            for dtype in ("fp32", "int8"):
                saved[dtype] = str(Path(scratch) / f"{views}_{dtype}.npz")
                config = {"preset": args.preset, "views": views, "dtype": dtype, "threads": THREADS,
                          "repeats": REPEATS[views], "save_to": saved[dtype],
                          "profile": views == 3 and dtype == "fp32", "load_average": round(os.getloadavg()[0], 2)}
                run = run_in_subprocess("run", config)
                if run["profile"]:
                    results["profile"] = run.pop("profile")
                else:
                    run.pop("profile")
                results["runs"].append(run)
                print(f"{views} views {dtype}: median {run['median_s']} s, peak {run['peak_rss_gib']} GiB", flush=True)
            comparison = compare(dict(np.load(saved["fp32"])), dict(np.load(saved["int8"])))
            results["comparisons"].append({"views": views, **comparison})
            print(f"{views} views: int8 vs fp32 renders {comparison['psnr_mean_db']} dB mean", flush=True)
    results["trained_comparisons"] = run_in_subprocess("trained", {"threads": THREADS})
    results["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    results["verdict"] = verdict(results)
    results["benchmark_s"] = round(time.perf_counter() - started, 1)
    previous = args.out.with_suffix(".json")
    if previous.exists():  # a --parts diagnosis of the same network stays
        old = json.loads(previous.read_text())
        results.update({k: old[k] for k in ("parts", "parts_load_average") if k in old})
    write(results, args.out)
    print(f"{results['verdict']}\nwrote {args.out.with_suffix('.json')} and .md in {results['benchmark_s']} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
