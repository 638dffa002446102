"""`yonosplat render`: a Gaussian PLY seen from the cameras of a transforms.json -> PNGs."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ..errors import InputError
from ..io.output_set import OutputSet


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "render", help="render a Gaussian PLY from the cameras of a transforms.json",
        description="Render a 3DGS PLY at every camera of a nerfstudio transforms.json; writes one PNG per "
                    "frame, named after the stem of the frame's file_path.")
    p.add_argument("--ply", type=Path, required=True, help="Gaussian splat PLY (3DGS layout)")
    p.add_argument("--cameras", type=Path, required=True, help="nerfstudio transforms.json (OpenGL c2w)")
    p.add_argument("--out", type=Path, required=True, help="output folder for the PNGs")
    p.add_argument("--background", default="0,0,0", help="background colour r,g,b in [0, 1] (default black)")
    p.add_argument("--device", default="auto", help="auto (CUDA when available), cpu, cuda, cuda:1 ...")
    p.set_defaults(func=run)


def parse_background(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(0.0 <= v <= 1.0 for v in values):
        raise InputError(f"--background {text!r}: give three numbers in [0, 1] separated by commas, e.g. 1,1,1")
    return values


def output_names(file_paths) -> list[str]:
    """PNG name per frame: the stem of its file_path; repeated stems get a numbered suffix."""
    names, seen = [], {}
    for file_path in file_paths:
        stem = Path(file_path).stem or "frame"
        count = seen.get(stem, 0)
        seen[stem] = count + 1
        names.append(f"{stem}.png" if count == 0 else f"{stem}_{count}.png")
    return names


def render_frames(scene, cameras, out_dir: Path, background, device, progress=None) -> list[Path]:
    """Render every camera, one at a time (their sizes may differ), and write the PNGs; returns their paths."""
    import torch

    from ..core.arrays import to_uint8
    from ..render import render
    from ..render.preview import write_png

    scene = scene.to_torch(device)
    written = []
    for index, name in enumerate(output_names(cameras.names)):
        with torch.no_grad():
            colours = render(scene, cameras[index], background=background, render_mode="RGB").colors
        written.append(write_png(out_dir / name, to_uint8(colours[0])))
        if progress is not None:
            progress(index + 1)
    return written


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from ..io.cameras import cameras_of, read_transforms
    from ..io.ply import read_ply
    from ..precision import resolve_device

    # Cheap checks of the output and every input first, so mistakes are reported before torch loads.
    outputs = OutputSet(args.out, ("*.png",))
    outputs.check()
    background = parse_background(args.background)
    cloud = read_ply(args.ply)
    frames = read_transforms(args.cameras)
    outputs.check(expected_bytes=sum(4 * f.width * f.height for f in frames))
    device = resolve_device(args.device)
    start = time.perf_counter()
    cameras = cameras_of(frames)
    with tqdm(total=len(frames), desc="render", unit="frame") as bar, outputs.staging() as folder:
        render_frames(cloud, cameras, folder, background, device, progress=lambda done: bar.update(1))
    seconds = time.perf_counter() - start
    print(f"{len(frames)} frames of {cloud.num_gaussians} Gaussians -> {args.out} "
          f"({seconds:.2f} s, {len(frames) / max(seconds, 1e-9):.2f} frames/s)")
    return 0
