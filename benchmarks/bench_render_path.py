"""`yonosplat render --path` on the demo's reconstruction: how long a path takes to build, to
render and to encode, and how close the mp4 is to the PNG frames.

    .venv/bin/yonosplat demo --out /tmp/bench_demo                  # once: the reconstruction
    flock /tmp/yonosplat-bench.lock .venv/bin/python benchmarks/bench_render_path.py

Runs the real command (a subprocess, CPU) for a loop through the demo's cameras and for an
orbit, then decodes each path.mp4 with PyAV. Writes benchmarks/results/render_path.json and .md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import av
import numpy as np
import torch
from PIL import Image

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
sys.path.insert(0, str(HERE))
from bench_model import cpu_name  # noqa: E402

from yonosplat.core.camera_path import interpolate_cameras  # noqa: E402
from yonosplat.evaluation.metrics import psnr  # noqa: E402
from yonosplat.io.cameras import cameras_of, read_transforms  # noqa: E402
from yonosplat.io.video import video_encoder  # noqa: E402


def path_build_seconds(transforms: Path, frames_per_camera: int, repeats: int = 20) -> float:
    cameras = cameras_of(read_transforms(transforms))
    width, height = int(cameras.widths[0]), int(cameras.heights[0])
    same = cameras.resized(width, height)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        interpolate_cameras(same.c2w, same.K, width, height, frames_per_camera, closed=True)
        best = min(best, time.perf_counter() - start)
    return best


def run_case(demo: Path, out: Path, path_args: list[str]) -> dict:
    command = [sys.executable, "-m", "yonosplat.cli", "render", "--ply", str(demo / "gaussians.ply"),
               "--cameras", str(demo / "transforms.json"), "--out", str(out), "--device", "cpu", *path_args]
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, timeout=3600)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(done.stderr)
    # The command's own figure covers rendering and encoding (not Python start-up and reading the PLY).
    seconds = float(re.search(r"\(([\d.]+) s, ", done.stdout).group(1))
    pngs = sorted(out.glob("frame_*.png"))
    with av.open(str(out / "path.mp4")) as container:
        stream = container.streams.video[0]
        codec, rate = stream.codec_context.name, float(stream.average_rate)
        decoded = [frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)]
    width, height = Image.open(pngs[0]).size
    as_batch = lambda rgb8: torch.from_numpy(rgb8 / 255.0).permute(2, 0, 1)[None]  # noqa: E731
    scores = [float(psnr(as_batch(frame[:height, :width]), as_batch(np.asarray(Image.open(png).convert("RGB")))))
              for frame, png in zip(decoded, pngs)]
    return {"args": " ".join(path_args), "frames": len(pngs), "video_frames": len(decoded),
            "size": [width, height], "video_size": [int(decoded[0].shape[1]), int(decoded[0].shape[0])],
            "codec": codec, "fps": rate, "mp4_bytes": (out / "path.mp4").stat().st_size,
            "command_wall_s": round(wall, 2), "render_and_encode_s": seconds,
            "s_per_frame": round(seconds / len(pngs), 3),
            "video_psnr_db": {"min": round(min(scores), 2), "mean": round(float(np.mean(scores)), 2)}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demo", type=Path, default=Path("/tmp/bench_demo"),
                        help="output folder of `yonosplat demo` (gaussians.ply, transforms.json)")
    parser.add_argument("--frames-per-camera", type=int, default=8)
    parser.add_argument("--orbit-frames", type=int, default=48)
    args = parser.parse_args()
    if not (args.demo / "gaussians.ply").is_file():
        raise SystemExit(f"no {args.demo / 'gaussians.ply'}: run `yonosplat demo --out {args.demo}` first")

    load_before = [round(x, 2) for x in os.getloadavg()]
    with tempfile.TemporaryDirectory() as tmp:
        cases = [run_case(args.demo, Path(tmp) / "loop", ["--path", "loop", "--frames-per-camera",
                                                          str(args.frames_per_camera)]),
                 run_case(args.demo, Path(tmp) / "orbit", ["--path", "orbit", "--orbit-frames",
                                                           str(args.orbit_frames)])]
    header = open(args.demo / "gaussians.ply", "rb").read(4096).decode("latin-1")
    splats = int(re.search(r"element vertex (\d+)", header).group(1))
    results = {
        "machine": f"{cpu_name()}, {os.cpu_count()} CPUs; {platform.platform()}, Python {platform.python_version()}, "
                   f"torch {torch.__version__}, PyAV {av.__version__} (encoder {video_encoder()})",
        "load_before": load_before, "load_after": [round(x, 2) for x in os.getloadavg()],
        "splats": splats,
        "path_build_s": path_build_seconds(args.demo / "transforms.json", 24),
        "cases": cases,
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "render_path.json").write_text(json.dumps(results, indent=2) + "\n")
    lines = [
        "# `yonosplat render --path` on the demo reconstruction",
        "",
        f"{results['machine']}. Load average before {load_before[0]}, after {results['load_after'][0]} "
        "(a shared machine: higher load means slower numbers). CPU rasterizer, one frame per call.",
        "",
        f"Building a closed path through the demo's cameras at 24 frames per camera (numpy): "
        f"{results['path_build_s'] * 1e3:.2f} ms (best of 20).",
        "",
        "| path | frames | size (video) | render + encode | per frame | command wall time | codec, fps | "
        "mp4 | video PSNR against the PNGs (min / mean) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for case in cases:
        lines.append(
            f"| `{case['args']}` | {case['frames']} (decoded: {case['video_frames']}) | "
            f"{case['size'][0]}x{case['size'][1]} ({case['video_size'][0]}x{case['video_size'][1]}) | "
            f"{case['render_and_encode_s']:.2f} s | {case['s_per_frame']:.3f} s | {case['command_wall_s']:.1f} s | "
            f"{case['codec']}, {case['fps']:g} | {case['mp4_bytes'] / 1024:.0f} KiB | "
            f"{case['video_psnr_db']['min']:.1f} / {case['video_psnr_db']['mean']:.1f} dB |")
    lines += ["", f"{splats:,} splats. The video is H.264 yuv420p at crf 18: colour at half resolution, "
              "which is most of the gap to the PNGs."]
    (RESULTS / "render_path.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
