"""`yonosplat render`: a Gaussian PLY seen from the cameras of a transforms.json -> PNGs, or
along a camera path through (or around) them -> numbered PNGs and an mp4."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ..core.camera_path import PATH_KINDS
from ..errors import InputError
from ..io.output_set import OutputSet
from ..options import OptionRange

VIDEO_NAME = "path.mp4"
DEFAULT_FRAMES_PER_CAMERA, DEFAULT_ORBIT_FRAMES, DEFAULT_FPS = 24, 120, 24.0
FRAMES_PER_CAMERA = OptionRange("frames_per_camera", "--frames-per-camera", None,
                                "a number of path frames per camera", 1, 100_000, integer=True)
ORBIT_FRAMES = OptionRange("orbit_frames", "--orbit-frames", None, "a number of orbit frames", 2, 1_000_000,
                           integer=True)
FPS = OptionRange("fps", "--fps", None, "frames per second of the video", 0.1, 1000.0)


def register(subparsers) -> None:
    from ..io.formats import all_extensions

    p = subparsers.add_parser(
        "render", help="render a Gaussian PLY from the cameras of a transforms.json",
        description="Render a 3DGS PLY at every camera of a nerfstudio transforms.json; writes one PNG per "
                    "frame, named after the stem of the frame's file_path. With --path, renders a smooth "
                    "camera path through or around those cameras instead, as PNGs and an mp4.")
    p.add_argument("--ply", type=Path, required=True,
                   help=f"Gaussian splat file ({', '.join(all_extensions())})")
    p.add_argument("--cameras", type=Path, required=True, help="nerfstudio transforms.json (OpenGL c2w)")
    p.add_argument("--out", type=Path, required=True, help="output folder for the PNGs")
    p.add_argument("--background", default="0,0,0", help="background colour r,g,b in [0, 1] (default black)")
    p.add_argument("--device", default="auto", help="auto (CUDA when available), cpu, cuda, cuda:1 ...")
    path = p.add_argument_group("camera path", "render a path instead of the cameras themselves: frames "
                                f"frame_0000.png ... and the video {VIDEO_NAME}")
    path.add_argument("--path", choices=PATH_KINDS,
                      help="cameras: through the cameras in file order; loop: the same, closed back to the first; "
                           "orbit: one turn around the splats' centre at the cameras' mean distance and height")
    path.add_argument("--frames-per-camera", type=FRAMES_PER_CAMERA.argparse_type, default=None,
                      help=f"frames from one camera to the next (cameras, loop; default {DEFAULT_FRAMES_PER_CAMERA})")
    path.add_argument("--orbit-frames", type=ORBIT_FRAMES.argparse_type, default=None,
                      help=f"frames of the orbit (default {DEFAULT_ORBIT_FRAMES})")
    path.add_argument("--fps", type=FPS.argparse_type, default=None, help=f"video frame rate (default {DEFAULT_FPS:g})")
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
    from ..io.formats import read_splats
    from ..precision import resolve_device

    # Cheap checks of the output and every input first, so mistakes are reported before torch loads.
    outputs = OutputSet(args.out, ("*.png", VIDEO_NAME))
    outputs.check()
    background = parse_background(args.background)
    check_path_options(args)
    cloud = read_splats(args.ply)
    frames = read_transforms(args.cameras)
    cameras = cameras_of(frames) if args.path is None else path_frames(args, cameras_of(frames), cloud)
    outputs.check(expected_bytes=sum(4 * int(w) * int(h) for w, h in cameras.sizes))
    device = resolve_device(args.device)
    start = time.perf_counter()
    with outputs.staging() as folder:
        with tqdm(total=len(cameras), desc="render", unit="frame") as bar:
            written = render_frames(cloud, cameras, folder, background, device, progress=lambda done: bar.update(1))
        if args.path is not None:
            write_path_video(folder / VIDEO_NAME, written, args.fps or DEFAULT_FPS)
    seconds = time.perf_counter() - start
    what = "frames" if args.path is None else f"frames of a '{args.path}' path (and {VIDEO_NAME})"
    print(f"{len(cameras)} {what} of {cloud.num_gaussians} Gaussians -> {args.out} "
          f"({seconds:.2f} s, {len(cameras) / max(seconds, 1e-9):.2f} frames/s)")
    return 0


def check_path_options(args: argparse.Namespace) -> None:
    """InputError for a path option that the chosen --path (or none) does not use; and, for a
    path, that the video can be written, before any work."""
    unused = {None: ("--frames-per-camera", "--orbit-frames", "--fps"),
              "cameras": ("--orbit-frames",), "loop": ("--orbit-frames",), "orbit": ("--frames-per-camera",)}
    for flag in unused[args.path]:
        if getattr(args, flag[2:].replace("-", "_")) is not None:
            chosen = "no --path" if args.path is None else f"--path {args.path}"
            raise InputError(f"{flag} applies to a camera path, and not with {chosen}; "
                             f"drop it or choose a --path that uses it")
    if args.path is not None:
        from ..io.video import video_encoder

        video_encoder()


def path_frames(args: argparse.Namespace, cameras, cloud):
    """The frames of --path as `Cameras` named frame_0000 ..., all of the first camera's image size."""
    import numpy as np

    from ..core.camera_path import make_path, splat_center
    from ..core.cameras import Cameras

    if args.path != "orbit" and len(cameras) < 2:
        raise InputError(f"--path {args.path} needs at least 2 cameras to fly through, but {args.cameras} has "
                         f"{len(cameras)}; add cameras to it or use --path orbit")
    width, height = int(cameras.widths[0]), int(cameras.heights[0])
    same_size = cameras.resized(width, height)  # the path's frames share one size: the first camera's
    center = splat_center(cloud.means, cloud.opacities) if args.path == "orbit" else None
    path = make_path(args.path, same_size.c2w, same_size.K, width, height,
                     frames_per_camera=args.frames_per_camera or DEFAULT_FRAMES_PER_CAMERA,
                     orbit_frames=args.orbit_frames or DEFAULT_ORBIT_FRAMES, center=center)
    names = [f"frame_{index:04d}" for index in range(len(path))]
    return Cameras(path.c2w, path.K, np.tile([width, height], (len(path), 1)), names)


def write_path_video(path: Path, frame_files: list[Path], fps: float) -> None:
    from tqdm import tqdm

    from ..io.images import load_image
    from ..io.video import write_mp4

    with tqdm(total=len(frame_files), desc="video", unit="frame") as bar:
        write_mp4(path, (load_image(file) for file in frame_files), fps, progress=lambda done: bar.update(1))
