"""Clean-up filters (yonosplat.edit, `yonosplat filter`) beside PlayCanvas splat-transform 3.10.2.

Run:  .venv/bin/python benchmarks/bench_filters.py [--count 1000000] [--repeats 3] [--demo PLY]
Writes benchmarks/results/filters.{json,md}.

1. What the floater, cluster and decimation filters keep, on the demo's reconstruction
   (``--demo``, a PLY with its transforms.json beside it) and on a synthetic sheet with planted
   floaters (tests/test_cleanup.py's scene): splats kept, planted floaters caught, and the
   PSNR of renders (backend rasterizer) against the unfiltered scene, ours beside
   splat-transform's same filter. A random drop of the same count stands beside decimation.
   splat-transform runs these three on a WebGPU adapter only: without a GPU, Mesa's software
   Vulkan driver (lavapipe, `bash tools/setup_lavapipe.sh`) gives it one on the same CPU
   cores; where it finds none, the table says so. A command past ``--limit`` seconds is
   stopped, and its row gives the limit as a lower bound.
2. Speed: each filter on ``--count`` splats of SH degree 3, PLY in and PLY out, wall clock
   of the whole command (`yonosplat filter` and `splat-transform`, both subprocesses,
   alternating; median of ``--repeats``), in one run on one machine; and, for ours, the
   time of the filter alone in process.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO / "backend"), str(REPO / "benchmarks"), str(REPO / "tests")]

from bench_formats import SPLAT_TRANSFORM, scene  # noqa: E402
from bench_model import cpu_name  # noqa: E402
from test_cleanup import surface_with_floaters  # noqa: E402
from test_formats import splat_transform_env  # noqa: E402

from yonosplat.commands.filter import parse_step  # noqa: E402
from yonosplat.core import Cameras  # noqa: E402
from yonosplat.errors import InputError  # noqa: E402
from yonosplat.io.ply import read_ply, write_ply  # noqa: E402

# (name, our options, splat-transform's); box and sphere are centred, so the frames agree.
SPEED_FILTERS = (
    ("NaN", ["--filter-nan"], ["-N"]),
    ("value opacity > 0.3", ["--filter-value", "opacity,gt,0.3"], ["-V", "opacity,gt,0.3"]),
    ("box", ["--filter-box=-2.5,-2.5,-2.5,2.5,2.5,2.5"], ["-B", "-2.5,-2.5,-2.5,2.5,2.5,2.5"]),
    ("sphere", ["--filter-sphere", "0,0,0,3"], ["-S", "0,0,0,3"]),
    ("harmonics 1", ["--filter-harmonics", "1"], ["-H", "1"]),
    ("floaters (defaults)", ["--filter-floaters"], ["-F"]),
    ("cluster (defaults)", ["--filter-cluster"], ["-C"]),
    ("decimate 50%", ["--decimate", "50%"], ["-d", "50%"]),
)
TARGET_AT_MOST_1X = {"NaN", "value opacity > 0.3", "box", "sphere", "harmonics 1"}


LIMIT_S = [1800.0]  # --limit: one command's wall clock at most


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


CPU_S: list[float] = [0.0]  # the CPU seconds (user + system) of the last command run_timed ran


def run_timed(command: list[str]) -> tuple[float | None, str]:
    """(wall-clock seconds, or None if it failed or ran past LIMIT_S; why, in one line); the
    command's CPU seconds, user + system of it and its children, go to CPU_S[0].
    splat-transform runs in tests/test_formats.py's environment for it: a private
    XDG_RUNTIME_DIR and, where there is no GPU, Mesa's lavapipe (tools/setup_lavapipe.sh)."""
    env = splat_transform_env()
    start, cpu = time.perf_counter(), _children_cpu()
    try:
        done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=LIMIT_S[0])
    except subprocess.TimeoutExpired:
        return None, f"stopped after {LIMIT_S[0]:.0f} s"
    seconds, CPU_S[0] = time.perf_counter() - start, _children_cpu() - cpu
    if done.returncode == 0:
        return seconds, ""
    lines = [line.strip(" ✗") for line in (done.stderr + done.stdout).splitlines() if "error" in line.lower()]
    return None, (lines[-1] if lines else f"exit {done.returncode}")[:200]


def ours(source: Path, target: Path, options: list[str]) -> list[str]:
    return [sys.executable, "-m", "yonosplat.cli", "filter", str(source), str(target), *options]


def theirs(source: Path, target: Path, options: list[str]) -> list[str]:
    return [str(SPLAT_TRANSFORM), "-q", "-w", str(source), *options, str(target)]


def speed(count: int, repeats: int, folder: Path) -> list[dict]:
    source = folder / "speed.ply"
    write_ply(source, scene(count))
    cloud = read_ply(source)
    rows = []
    for name, our_options, their_options in SPEED_FILTERS:
        times = {"ours": [], "theirs": []}
        cpu = {"ours": [], "theirs": []}
        error = ""
        for _ in range(repeats):
            seconds, _ = run_timed(ours(source, folder / "ours.ply", our_options))
            times["ours"].append(seconds)
            cpu["ours"].append(CPU_S[0])
            if error:  # theirs failed or ran past the limit: not again
                continue
            seconds, error = run_timed(theirs(source, folder / "theirs.ply", their_options))
            times["theirs"].append(seconds)
            cpu["theirs"].append(CPU_S[0])
        step = parse_step(our_options[0].split("=")[0], our_options[0].split("=")[1] if "=" in our_options[0]
                          else (our_options[1] if len(our_options) > 1 else ""))
        start = time.perf_counter()
        try:
            step.run(cloud)
            alone = time.perf_counter() - start
        except InputError:  # e.g. a cluster filter that would remove every splat (the command failed too)
            alone = None
        ours_s = float(np.median(times["ours"])) if None not in times["ours"] else None
        theirs_s = float(np.median(times["theirs"])) if None not in times["theirs"] else None
        stopped = error.startswith("stopped after")
        ours_cpu = float(np.median(cpu["ours"])) if ours_s else None
        theirs_cpu = float(np.median(cpu["theirs"])) if theirs_s else None
        rows.append({"filter": name, "ours_s": ours_s, "theirs_s": theirs_s, "ours_filter_alone_s": alone,
                     "ratio": ours_s / theirs_s if ours_s and theirs_s else None, "theirs_error": error,
                     "ours_cpu_s": ours_cpu, "theirs_cpu_s": theirs_cpu,
                     "cpu_ratio": ours_cpu / theirs_cpu if ours_cpu and theirs_cpu else None,
                     "ours_runs_s": times["ours"], "theirs_runs_s": times["theirs"],
                     "theirs_at_least_s": LIMIT_S[0] if stopped else None,
                     "ratio_at_most": ours_s / LIMIT_S[0] if stopped and ours_s else None,
                     "target": "<= 1x" if name in TARGET_AT_MOST_1X else "ratio stated"})
        print(rows[-1], flush=True)
    return rows


def look_at(position, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    """OpenCV c2w of a camera at ``position`` looking at ``target`` (y down)."""
    z = np.asarray(target, float) - np.asarray(position, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, -1.0, 0.0])
    x /= np.linalg.norm(x)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, np.cross(z, x), z, position
    return c2w


def psnr_against(reference: np.ndarray, cloud, cameras: Cameras) -> float:
    import torch

    from yonosplat.render import render

    with torch.no_grad():
        images = render(cloud, cameras, render_mode="RGB").colors.numpy()
    mse = np.mean((np.clip(images, 0, 1) - np.clip(reference, 0, 1)) ** 2)
    return float(10 * np.log10(1.0 / max(mse, 1e-12)))


def quality(name: str, source: Path, cameras: Cameras, filters: list, folder: Path, is_floater=None) -> list[dict]:
    """One row per filter and tool: kept, floaters caught, PSNR against the unfiltered scene."""
    import torch

    from yonosplat.render import render

    original = read_ply(source)
    with torch.no_grad():
        reference = render(original, cameras, render_mode="RGB").colors.numpy()
    key = {bytes(row): i for i, row in enumerate(np.ascontiguousarray(original.means).view("V12").ravel())} \
        if is_floater is not None else None
    rows = []
    for label, our_options, their_options in filters:
        for tool, command in (("yonosplat", ours(source, folder / "o.ply", our_options) if our_options else None),
                              ("splat-transform", theirs(source, folder / "t.ply", their_options)
                               if their_options else None)):
            if command is None:
                continue
            target = Path(command[5] if tool == "yonosplat" else command[-1])
            seconds, error = run_timed(command)
            row = {"scene": name, "filter": label, "tool": tool, "total": original.num_gaussians}
            if seconds is None:
                rows.append(dict(row, error=error))
                continue
            kept = read_ply(target)
            row.update(kept=kept.num_gaussians, psnr_db=psnr_against(reference, kept, cameras), seconds=seconds)
            if key is not None:
                survivors = np.array([key[bytes(r)] for r in np.ascontiguousarray(kept.means).view("V12").ravel()
                                      if bytes(r) in key], dtype=int)
                alive = np.zeros(original.num_gaussians, bool)
                alive[survivors] = True
                row.update(floaters=int(is_floater.sum()), floaters_caught=int((~alive & is_floater).sum()),
                           surface_lost=int((~alive & ~is_floater).sum()))
            rows.append(row)
            print(row, flush=True)
    return rows


def random_drop(source: Path, target: Path, fraction: float) -> None:
    cloud = read_ply(source)
    keep = np.zeros(cloud.num_gaussians, bool)
    keep[np.random.default_rng(0).permutation(cloud.num_gaussians)[: int(round(cloud.num_gaussians * fraction))]] = True
    write_ply(target, cloud[keep])


def synthetic(folder: Path) -> list[dict]:
    cloud, is_floater = surface_with_floaters(count=50000, floaters=500)
    source = folder / "synthetic.ply"
    write_ply(source, cloud)
    positions = [(x, y, -3.0) for x in (-0.8, 0.8) for y in (-0.6, 0.6)]
    cameras = Cameras.of_size(np.stack([look_at(p) for p in positions]),
                              np.tile([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]], (4, 1, 1)), 160, 120)
    filters = [("floaters 0.05,0.1,0.004", ["--filter-floaters"], ["-F"]),
               ("cluster 0.25,0.999,0.1", ["--filter-cluster", "0.25,0.999,0.1"], ["-C", "0.25,0.999,0.1"]),
               ("decimate 50%", ["--decimate", "50%"], ["-d", "50%"])]
    rows = quality("synthetic sheet + planted floaters", source, cameras, filters, folder, is_floater)
    return rows + _random_rows("synthetic sheet + planted floaters", source, cameras, folder, is_floater)


def _random_rows(name, source, cameras, folder, is_floater=None) -> list[dict]:
    random_drop(source, folder / "random.ply", 0.5)
    original, kept = read_ply(source), read_ply(folder / "random.ply")
    import torch

    from yonosplat.render import render

    with torch.no_grad():
        reference = render(original, cameras, render_mode="RGB").colors.numpy()
    return [{"scene": name, "filter": "random 50% (baseline)", "tool": "numpy", "total": original.num_gaussians,
             "kept": kept.num_gaussians, "psnr_db": psnr_against(reference, kept, cameras)}]


def demo(ply: Path, folder: Path) -> list[dict]:
    from yonosplat.io.cameras import cameras_of, read_transforms

    cameras = cameras_of(read_transforms(ply.parent / "transforms.json")).fit_within(160)
    cameras = cameras.resized(int(cameras.widths[0]), int(cameras.heights[0]))  # one size for one render call
    cloud = read_ply(ply)
    extent = float(np.percentile(np.linalg.norm(cloud.means - np.median(cloud.means, 0), axis=1), 90))
    cluster = f"{extent / 5:.4g},0.999,0.1"  # finer grids split this faint scene (median opacity 0.06)
    filters = [("floaters 0.05,0.1,0.004", ["--filter-floaters"], ["-F"]),
               (f"floaters {extent / 100:.3g},0.1,0.004", ["--filter-floaters", f"{extent / 100:.4g},0.1,0.004"],
                ["-F", f"{extent / 100:.4g},0.1,0.004"]),
               (f"cluster {cluster}", ["--filter-cluster", cluster], ["-C", cluster]),
               ("decimate 50%", ["--decimate", "50%"], ["-d", "50%"])]
    rows = quality(f"demo reconstruction ({ply.name})", ply, cameras, filters, folder)
    return rows + _random_rows(f"demo reconstruction ({ply.name})", ply, cameras, folder)


def markdown(result: dict) -> str:
    lines = ["# Clean-up filters beside PlayCanvas splat-transform 3.10.2", "",
             f"{result['cpu']}; {result['date']}. `benchmarks/bench_filters.py`.", "",
             f"splat-transform's WebGPU device (floaters, cluster, decimation): {result['webgpu']}.", "",
             "## What floaters, cluster and decimation keep", "",
             *([f"(From the run of {result['quality_from']}.)", ""] if result.get("quality_from") else []),
             "PSNR: renders (backend rasterizer) of the filtered scene against the unfiltered one, from the "
             "scene's cameras.", "",
             "| scene | filter | tool | kept of total | planted floaters caught | surface splats lost | PSNR (dB) |",
             "|---|---|---|---|---|---|---|"]
    for row in result["quality"]:
        if "error" in row:
            lines.append(f"| {row['scene']} | {row['filter']} | {row['tool']} | not run: {row['error']} | | | |")
            continue
        caught = f"{row['floaters_caught']} of {row['floaters']}" if "floaters" in row else ""
        lost = str(row.get("surface_lost", ""))
        lines.append(f"| {row['scene']} | {row['filter']} | {row['tool']} | {row['kept']:,} of {row['total']:,} | "
                     f"{caught} | {lost} | {row['psnr_db']:.1f} |")
    lines += ["", f"## Speed: {result['count']:,} splats of SH degree 3, PLY in and PLY out", "",
              *([f"(From the run of {result['speed_from']}.)", ""] if result.get("speed_from") else []),
              f"The whole command, median of {result['repeats']} alternating runs each: wall clock, and CPU time "
              "(user + system, of the command and its children; steadier than the wall clock on a shared "
              "machine). Ratio: ours / theirs, of the medians; paired: the median of each run's ours / the "
              "theirs run after it (the pairs share the machine's load of the moment).", "",
              "| filter | yonosplat filter (s) | splat-transform (s) | ratio | paired | CPU ours (s) | CPU theirs (s) "
              "| CPU ratio | target | ours, the filter alone (s) |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for row in result["speed"]:
        theirs_text = f"{row['theirs_s']:.2f}" if row["theirs_s"] else f"not run: {row['theirs_error']}"
        ratio = f"{row['ratio']:.2f}x" if row["ratio"] else "n/a"
        if row.get("theirs_at_least_s"):
            theirs_text = f"> {row['theirs_at_least_s']:.0f} (stopped, not finished)"
            ratio = f"< {row['ratio_at_most']:.3f}x"
        ours_text = f"{row['ours_s']:.2f}" if row["ours_s"] else "failed"
        cpu = [f"{row[key]:.2f}" if row.get(key) else "" for key in ("ours_cpu_s", "theirs_cpu_s")]
        cpu_ratio = f"{row['cpu_ratio']:.2f}x" if row.get("cpu_ratio") else ""
        alone = f"{row['ours_filter_alone_s']:.3f}" if row["ours_filter_alone_s"] is not None else "failed"
        pairs = [a / b for a, b in zip(row.get("ours_runs_s", []), row.get("theirs_runs_s", [])) if a and b]
        paired = f"{np.median(pairs):.2f}x" if pairs and row["ratio"] else ""
        lines.append(f"| {row['filter']} | {ours_text} | {theirs_text} | {ratio} | {paired} | {cpu[0]} | {cpu[1]} | "
                     f"{cpu_ratio} | {row['target']} | {alone} |")
    return "\n".join(lines) + "\n"


def save(result: dict) -> None:
    out = REPO / "benchmarks" / "results"
    (out / "filters.json").write_text(json.dumps(result, indent=1))
    (out / "filters.md").write_text(markdown(result))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--demo", type=Path, help="the demo's gaussians.ply (transforms.json beside it)")
    parser.add_argument("--limit", type=float, default=1800.0,
                        help="seconds one command of the quality tables may run; past it the row says so")
    parser.add_argument("--speed-limit", type=float,
                        help="the same for the speed table (default --limit): a stopped row gives a lower bound")
    parser.add_argument("--only", choices=("speed", "quality"),
                        help="run one part; the other part's rows are kept from the results file (with its date)")
    args = parser.parse_args()
    icd = splat_transform_env().get("VK_ICD_FILENAMES", "")
    webgpu = (f"Mesa lavapipe {(REPO / '.node' / 'lavapipe' / '.version').read_text().strip()}, software "
              "Vulkan on the same CPU" if ".node/lavapipe" in icd else icd or "the machine's own Vulkan driver")
    result = {"cpu": cpu_name(), "webgpu": webgpu, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
              "count": args.count,
              "repeats": args.repeats, "limit_s": args.limit, "speed_limit_s": args.speed_limit or args.limit,
              "quality": [], "speed": []}
    if args.only:  # the other part as the last run left it
        kept = "quality" if args.only == "speed" else "speed"
        previous = json.loads((REPO / "benchmarks" / "results" / "filters.json").read_text())
        result[kept], result[f"{kept}_from"] = previous[kept], previous.get(f"{kept}_from", previous["date"])
        if kept == "speed":
            result.update({key: previous[key] for key in ("count", "repeats", "speed_limit_s")})
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        # The speed table first, then the quality tables, saved after each part: a long run that is
        # stopped keeps what it measured.
        if args.only != "quality":
            LIMIT_S[0] = result["speed_limit_s"]
            result["speed"] = speed(args.count, args.repeats, folder)
            save(result)
        if args.only != "speed":
            LIMIT_S[0] = args.limit
            result["quality"] = synthetic(folder)
            save(result)
            if args.demo:
                result["quality"] += demo(args.demo, folder)
                save(result)
    print(markdown(result))


if __name__ == "__main__":
    main()
