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


def output_names(frames) -> list[str]:
    """PNG name per frame: the stem of its file_path; repeated stems get a numbered suffix."""
    names, seen = [], {}
    for frame in frames:
        stem = Path(frame.file_path).stem or "frame"
        count = seen.get(stem, 0)
        seen[stem] = count + 1
        names.append(f"{stem}.png" if count == 0 else f"{stem}_{count}.png")
    return names


def resolve_device(name: str):
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise InputError(f"--device {name!r}: not a device; use auto, cpu, cuda or cuda:N") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"--device {name}: CUDA is not available here; use --device cpu")
    return device


def render_frames(cloud, frames, out_dir: Path, background, device, progress=None) -> list[Path]:
    """Render every frame and write the PNGs; returns their paths."""
    import numpy as np
    import torch

    from ..render import rasterize
    from ..render.preview import to_uint8, write_png

    def tensor(array):
        return torch.as_tensor(np.ascontiguousarray(array), dtype=torch.float32, device=device)

    means, quats, scales = tensor(cloud.means), tensor(cloud.rotations), tensor(cloud.scales)
    opacities, sh = tensor(cloud.opacities), tensor(cloud.sh)
    bg = tensor(np.asarray(background, dtype=np.float32)[None])
    written = []
    for index, (frame, name) in enumerate(zip(frames, output_names(frames))):
        viewmat = tensor(np.linalg.inv(frame.c2w))[None]
        with torch.no_grad():
            colours, _, _ = rasterize(means, quats, scales, opacities, sh, viewmat, tensor(frame.K)[None],
                                      frame.width, frame.height, sh_degree=cloud.sh_degree, backgrounds=bg)
        written.append(write_png(out_dir / name, to_uint8(colours[0])))
        if progress is not None:
            progress(index + 1)
    return written


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from ..io.cameras import read_transforms
    from ..io.ply import read_ply

    # Cheap checks of the output and every input first, so mistakes are reported before torch loads.
    outputs = OutputSet(args.out, ("*.png",))
    outputs.check()
    background = parse_background(args.background)
    cloud = read_ply(args.ply)
    frames = read_transforms(args.cameras)
    outputs.check(expected_bytes=sum(4 * f.width * f.height for f in frames))
    device = resolve_device(args.device)
    start = time.perf_counter()
    with tqdm(total=len(frames), desc="render", unit="frame") as bar, outputs.staging() as folder:
        render_frames(cloud, frames, folder, background, device, progress=lambda done: bar.update(1))
    seconds = time.perf_counter() - start
    print(f"{len(frames)} frames of {cloud.num_gaussians} Gaussians -> {args.out} "
          f"({seconds:.2f} s, {len(frames) / max(seconds, 1e-9):.2f} frames/s)")
    return 0
