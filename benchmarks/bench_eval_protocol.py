"""Wall time of the whole evaluation protocol through the command line, as a user runs it.

3 procedural scenes (`yonosplat make-data --engine raycast`, 224x224, 12 frames), each with
2 context views (frames 0 and 10) and 4 targets between them; the bundled default model;
`yonosplat eval` with pose alignment (100 steps) and post-optimisation (200 steps), the
paper's protocol. Also `yonosplat reconstruct` of the packaged sample views with
`--refine 200`, three times (the machine's noise is reported, not hidden). Both are real
subprocesses; the times include start-up and model loading.

Run:  .venv/bin/python benchmarks/bench_eval_protocol.py [--scenes 3] [--skip-refine]
Writes benchmarks/results/eval_protocol.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
SAMPLES = REPO / "backend" / "yonosplat" / "assets" / "samples" / "scene"
sys.path.insert(0, str(REPO / "benchmarks"))
from bench_model import cpu_name  # noqa: E402


def yonosplat(*args: str) -> tuple[float, str]:
    """Run the command line; (wall seconds, stderr). A failure stops the benchmark."""
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "yonosplat.cli", *args], capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"yonosplat {' '.join(args)} failed ({done.returncode}):\n{done.stderr[-3000:]}")
    return seconds, done.stderr


def bench_eval(folder: Path, scenes: int, align_steps: int, post_opt_steps: int) -> dict:
    data = folder / "data"
    yonosplat("make-data", "--out", str(data), "--scenes", str(scenes), "--frames", "12", "--size", "224",
              "--engine", "raycast", "--test-fraction", "1.0")
    from yonosplat.data import re10k

    index = {record.key: {"context": [0, 10], "target": [2, 4, 6, 8]}
             for record in re10k.iter_scenes(data / "re10k", "test")}
    index_path = folder / "index.json"
    index_path.write_text(json.dumps(index))
    out = folder / "eval"
    seconds, _ = yonosplat("eval", "--data", str(data / "re10k"), "--index", str(index_path), "--out", str(out),
                           "--align-steps", str(align_steps), "--post-opt-steps", str(post_opt_steps),
                           "--device", "cpu")
    metrics = json.loads((out / "metrics.json").read_text())
    mean = metrics["mean"]
    return {"scenes": mean["scenes"], "targets": mean["targets"], "context_views": 2, "size": "224x224",
            "align_steps": align_steps, "post_opt_steps": post_opt_steps, "wall_s": seconds,
            "stage_s_per_scene": mean["timings"], "psnr": mean["psnr"], "ssim": mean["ssim"],
            "auc@20": mean["auc@20"]}


def bench_refine(folder: Path, steps: int, runs: int) -> dict:
    """`reconstruct` once without refinement, then ``runs`` times with it: on a shared machine
    one run can be 10 % slower than the next, so every run is reported, with the minimum
    and the median."""
    images = sorted(str(p) for p in SAMPLES.glob("view_*.jpg"))
    plain, _ = yonosplat("reconstruct", *images, "--out", str(folder / "plain"))
    rows = []
    for run in range(runs):
        out = folder / f"refined_{run}"
        refined, _ = yonosplat("reconstruct", *images, "--refine", str(steps), "--out", str(out))
        report = json.loads((out / "report.json").read_text()).get("refine")
        rows.append({"reconstruct_and_refine_s": refined, "refine_s": refined - plain, "refine_report": report})
    seconds = [row["refine_s"] for row in rows]
    return {"views": len(images), "steps": steps, "reconstruct_s": plain, "runs": rows,
            "refine_s_min": min(seconds), "refine_s_median": float(statistics.median(seconds))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=3)
    parser.add_argument("--align-steps", type=int, default=100)
    parser.add_argument("--post-opt-steps", type=int, default=200)
    parser.add_argument("--refine-steps", type=int, default=200)
    parser.add_argument("--refine-runs", type=int, default=3, help="refined reconstructions to time")
    parser.add_argument("--skip-refine", action="store_true")
    args = parser.parse_args()
    result = {"cpu": cpu_name(), "cpus": os.cpu_count(), "load_average_before": os.getloadavg()}
    with tempfile.TemporaryDirectory() as tmp:
        result["eval"] = bench_eval(Path(tmp), args.scenes, args.align_steps, args.post_opt_steps)
        if not args.skip_refine:
            result["refine"] = bench_refine(Path(tmp), args.refine_steps, args.refine_runs)
    result["load_average_after"] = os.getloadavg()
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "eval_protocol.json").write_text(json.dumps(result, indent=1))
    e = result["eval"]
    lines = ["# The evaluation protocol and `--refine`, end to end on the command line", "",
             f"{result['cpus']} cores ({result['cpu']}), load average {result['load_average_before'][0]:.2f} before, "
             f"{result['load_average_after'][0]:.2f} after. Written by `benchmarks/bench_eval_protocol.py`; "
             "times include process start and model loading.", "",
             f"`yonosplat eval`: {e['scenes']} scenes x {e['targets'] // max(e['scenes'], 1)} targets, "
             f"{e['context_views']} context views at {e['size']}, {e['align_steps']} alignment steps, "
             f"{e['post_opt_steps']} post-optimisation steps, the bundled model (issue 17's target: under 300 s).", "",
             "| measure | value |", "|---|---|",
             f"| wall time | {e['wall_s']:.1f} s |"]
    lines += [f"| {stage} (mean per scene) | {value:.1f} s |" for stage, value in e["stage_s_per_scene"].items()]
    lines += [f"| PSNR / SSIM / AUC@20 | {e['psnr']:.2f} dB / {e['ssim']:.3f} / {e['auc@20']:.3f} |"]
    if "refine" in result:
        r = result["refine"]
        lines += ["", f"`yonosplat reconstruct` of the {r['views']} sample views with `--refine {r['steps']}` "
                  f"(issue 17's target: refinement under 120 s): {len(r['runs'])} runs one after another, and "
                  f"`reconstruct` alone once, {r['reconstruct_s']:.1f} s. Refinement is a run's time less that.", "",
                  "| run | reconstruct + refine | refinement | as report.json times it | context PSNR |",
                  "|---|---|---|---|---|"]
        for number, run in enumerate(r["runs"], 1):
            report = run["refine_report"] or {}
            psnr = (f"{report['context_psnr_before']:.2f} -> {report['context_psnr_after']:.2f} dB"
                    if report else "-")
            timed = f"{report['seconds']:.1f} s" if report else "-"
            lines.append(f"| {number} | {run['reconstruct_and_refine_s']:.1f} s | {run['refine_s']:.1f} s | "
                         f"{timed} | {psnr} |")
        lines += ["", f"Refinement: minimum {r['refine_s_min']:.1f} s, median {r['refine_s_median']:.1f} s."]
    (RESULTS / "eval_protocol.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
