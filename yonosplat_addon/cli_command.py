"""Batch use: ``blender -b -c yonosplat reconstruct IMAGES... --out scene.blend``.

Registered with ``bpy.utils.register_cli_command``; ``tools/blender_reconstruct.py``
calls the same ``main`` for ``blender -b -P``. It needs no registered operators, only
the runner, the scene builder and the splat object, so it also works when the add-on
is imported straight from a repository checkout.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

from yonosplat.errors import Cancelled, InputError
from yonosplat.options import RANGES

from . import reporting, runner, scene_builder

PROG = "blender -b -c yonosplat"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description="YoNoSplat in batch mode")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    rec = sub.add_parser("reconstruct", help="reconstruct images or a video into a .blend file")
    rec.add_argument("inputs", nargs="+", metavar="IMAGES", help="image files, folders of images or a video")
    rec.add_argument("--out", required=True, help="the .blend file to write")
    rec.add_argument("--cameras", help="known cameras: a transforms.json or a COLMAP text folder/file, "
                     "matched to the images by file name (else by order)")
    rec.add_argument("--camera-use", choices=["poses", "intrinsics", "both"], default="both",
                     help="what to take from --cameras (default: both)")
    rec.add_argument("--checkpoint", help="model checkpoint (default: the bundled model)")
    rec.add_argument("--preset", help=argparse.SUPPRESS)  # e.g. "tiny": an untrained network for tests
    rec.add_argument("--views", type=RANGES["views"].argparse_type, help="sample this many views evenly from the inputs")
    rec.add_argument("--zup", action="store_true", help="turn the OpenCV world (y down) into Blender's Z-up")
    rec.add_argument("--device", default="auto", help="auto, cpu, cuda or mps (default: auto)")
    rec.add_argument("--prune-threshold", type=RANGES["prune_threshold"].argparse_type, default=0.005,
                     help="drop Gaussians below this opacity, in [0, 1)")
    rec.add_argument("--preview-density", type=RANGES["preview_density"].argparse_type, default=0.2,
                     help="fraction of splats shown in the viewport")
    return parser


class _ConsoleProgress:
    """tqdm when Blender's Python has it, else plain lines."""

    def __init__(self):
        try:
            from tqdm import tqdm

            self._bar = tqdm(total=100, unit="%", file=sys.stdout, leave=True)
        except ImportError:
            self._bar = None
        self._last = ""

    def __call__(self, stage: str, fraction: float) -> None:
        percent = int(round(100 * max(0.0, min(1.0, fraction))))
        if self._bar is not None:
            self._bar.set_description(stage)
            self._bar.update(percent - self._bar.n)
        elif f"{stage}{percent}" != self._last:
            print(f"yonosplat: {stage} {percent}%", flush=True)
        self._last = f"{stage}{percent}"

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def _blend_path(path: str) -> str:
    path = os.path.abspath(path)
    if not path.lower().endswith(".blend"):
        raise InputError(f"--out {path} must end in .blend")
    folder = os.path.dirname(path)
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as exc:
        raise OSError(f"cannot write {path}: cannot create its folder ({exc.strerror}); choose another --out") from exc
    if not os.access(folder, os.W_OK) or (os.path.exists(path) and not os.access(path, os.W_OK)):
        raise PermissionError(f"cannot write {path}: the folder or file is read-only; choose another --out")
    return path


def save_blend(path: str) -> None:
    """Save a copy of the current file to ``path`` through a temporary name (atomic)."""
    import bpy

    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".yonosplat-", suffix=".blend", dir=folder)
    os.close(fd)
    os.unlink(tmp)  # an existing file would make Blender keep a .blend1 backup of it
    try:
        bpy.ops.wm.save_as_mainfile(filepath=tmp, copy=True, check_existing=False, compress=False)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def run_reconstruct(args) -> int:
    import bpy

    from . import jobs

    out = _blend_path(args.out)
    known = []
    if args.cameras:
        from . import camera_files

        known = camera_files.read_known_cameras(args.cameras)
    use_poses = bool(args.cameras) and args.camera_use in ("poses", "both")
    use_intrinsics = bool(args.cameras) and args.camera_use in ("intrinsics", "both")
    request = runner.ReconstructionRequest(
        inputs=[os.path.abspath(p) for p in args.inputs], views=args.views, known_cameras=known,
        known_cameras_source=args.cameras or "",
        use_known_poses=use_poses, use_known_intrinsics=use_intrinsics,
        checkpoint=args.checkpoint, preset=args.preset, device=args.device,
        prune_threshold=args.prune_threshold,
    )
    bar = _ConsoleProgress()
    listener = lambda job, stage, fraction: bar(stage, fraction)  # noqa: E731
    jobs.progress_listeners.append(listener)
    try:
        outcome = jobs.ReconstructionJob(request).run_sync()
    finally:
        jobs.progress_listeners.remove(listener)
        bar.close()
    name = scene_builder.collection_name_for(request.inputs)
    collection = scene_builder.build_result(
        bpy.context.scene, outcome, name, z_up=args.zup and not use_poses,
        preview_density=args.preview_density, poses_from_scene=use_poses,
    )
    save_blend(out)
    recon = outcome.reconstruction
    print(f"yonosplat: {recon.num_gaussians} Gaussians from {recon.num_views} views "
          f"in collection '{collection.name}' -> {out}", flush=True)
    return 0


def main(argv: list[str]) -> int:
    """Parse and run; returns the exit code (2 for bad input, 130 when cancelled)."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse exits on --help and on bad arguments
        return int(exc.code or 0)
    try:
        return run_reconstruct(args)
    except Cancelled:
        print(f"{PROG} {args.command}: cancelled", file=sys.stderr)
        return 130
    except Exception as exc:
        _level, message = reporting.failure(exc, in_panel_words=False)  # prints a bug's traceback
        print(f"{PROG} {args.command}: error: {message}", file=sys.stderr)
        return 2 if isinstance(exc, reporting.USER_ERRORS) else 1


def register():
    import bpy

    return bpy.utils.register_cli_command("yonosplat", main)


def unregister(handle) -> None:
    import bpy

    if handle is not None:
        bpy.utils.unregister_cli_command(handle)
