"""`yonosplat reconstruct`: images, folders or a video -> gaussians.ply + cameras + report."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_write
from ..io.output_set import OutputSet
from ..options import RANGES

# What `reconstruct` writes into --out (the folder is replaced by a new set as a whole).
OUTPUTS = ("gaussians.*", "transforms.json", "colmap", "preview.png", "report.json")
# A generous size of the outputs per input view: one Gaussian per pixel of a 256x256
# network input with SH degree 3 (62 float32 numbers each) in the PLY.
BYTES_PER_VIEW = 256 * 256 * 62 * 4


def register(subparsers) -> None:
    from ..io.formats import FORMATS

    p = subparsers.add_parser(
        "reconstruct", help="images -> 3D Gaussians and cameras",
        description="Reconstruct a Gaussian scene from images, folders of images or a video. Writes "
                    "gaussians.ply, transforms.json (nerfstudio), colmap/ (COLMAP text), preview.png and report.json.")
    p.add_argument("inputs", nargs="+", help="image files, folders of images, or a video")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--views", type=RANGES["views"].argparse_type, default=None,
                   help="use this many evenly spaced images / video frames")
    p.add_argument("--cameras", type=Path, default=None,
                   help="transforms.json (nerfstudio convention) with known poses and intrinsics; frames are matched "
                        "to the inputs by file name")
    p.add_argument("--pose-free", action="store_true", help="ignore the poses in --cameras (predict them)")
    p.add_argument("--no-intrinsics", action="store_true", help="ignore the intrinsics in --cameras (predict focal)")
    add_model_arguments(p)
    p.add_argument("--prune", type=RANGES["prune_threshold"].argparse_type, default=0.005,
                   help="drop Gaussians below this opacity, in [0, 1) (default 0.005)")
    p.add_argument("--format", default="ply", choices=list(FORMATS),
                   help="file format of the Gaussians (default ply: gaussians.ply): "
                        + "; ".join(f"{key} ({entry.extension}) loses {entry.loses}" for key, entry in FORMATS.items()))
    p.add_argument("--refine", type=RANGES["refine_steps"].argparse_type, default=0, metavar="STEPS",
                   help="post-optimise context poses, means and colours for STEPS Adam steps (paper: 200)")
    p.set_defaults(func=run)


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", default=None, help="model checkpoint (default: the bundled model)")
    p.add_argument("--preset", default=None, help="with no checkpoint: an untrained network of this size (tests)")
    p.add_argument("--trust-checkpoint", action="store_true",
                   help="allow full unpickling of a .ckpt file (runs code from it: only for files you trust)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1 ...")
    p.add_argument("--dtype", default="auto", choices=["auto", "fp32", "bf16", "int8"],
                   help="network precision (default auto: bf16 where the hardware multiplies bf16 natively, i.e. "
                        "CPUs with AMX or AVX512_BF16 and bf16-capable GPUs, else fp32; bf16 elsewhere is emulated "
                        "and several times slower; int8: the transformer layers quantised, CPU only)")


def cameras_from_transforms(transforms_path: Path, names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(c2w, K) of each input, its frame in a transforms.json found by name (io.cameras.match_frames)."""
    from ..io.cameras import match_frames, read_transforms

    frames = read_transforms(transforms_path)
    chosen = [frames[i] for i in match_frames([f.file_path for f in frames], names, str(transforms_path))]
    return np.stack([f.c2w for f in chosen]), np.stack([f.K for f in chosen])


def run(args: argparse.Namespace) -> int:
    from .. import api
    from ..io.images import collect_inputs, load_images
    from ._progress import progress_bar

    outputs = OutputSet(args.out, OUTPUTS)
    outputs.check()  # before anything is read or loaded
    sources = collect_inputs(args.inputs, views=args.views)
    outputs.check(expected_bytes=len(sources) * BYTES_PER_VIEW)
    images, names = load_images(sources)
    intrinsics = c2w = None
    if args.cameras is not None:
        c2w, intrinsics = cameras_from_transforms(args.cameras, names)
        if args.pose_free:
            c2w = None
        if args.no_intrinsics:
            intrinsics = None
    t_load = time.perf_counter()
    model = api.load_model(args.checkpoint, device=args.device, preset=args.preset,
                           trust_checkpoint=args.trust_checkpoint, dtype=args.dtype)
    load_seconds = time.perf_counter() - t_load
    if not model.info.get("trained", False):
        print(f"warning: the model '{model.info['name']}' is untrained; its output is not a real reconstruction")
    with progress_bar("reconstruct") as update:
        recon = api.reconstruct(model, images, intrinsics=intrinsics, c2w=c2w, prune_threshold=args.prune,
                                dtype=args.dtype, progress=update, names=names)
    if args.refine > 0:
        from ..refine import refine_reconstruction

        with progress_bar("refine") as update:
            recon = refine_reconstruction(recon, steps=args.refine, progress=update)
    for warning in recon.info.get("warnings", []):
        print(f"warning: {warning}")
    warn_if_empty(recon)
    with outputs.staging() as folder:
        written = write_outputs(recon, folder, load_seconds, splat_format=args.format)
    if written["quantised"]:
        print(f"note: {written['quantised']}")
    print(f"{_count(recon.num_gaussians, 'Gaussian')} from {_count(recon.num_views, 'view')} -> {args.out}")
    return 0


def _count(number: int, noun: str) -> str:
    return f"{number:,} {noun}" + ("" if number == 1 else "s")


def warn_if_empty(recon) -> None:
    if recon.num_gaussians == 0:
        prune = recon.info.get("prune_threshold")
        print(f"warning: no Gaussian is left: every one has an opacity below the prune threshold {prune:g} "
              f"(--prune); lower it to keep some")


def write_outputs(recon, out: Path, model_load_seconds: float | None = None, splat_format: str = "ply") -> dict:
    """gaussians.<format>, transforms.json + colmap/, preview.png and report.json in `out`;
    returns what the splat format quantised ({"format", "quantised"})."""
    from ..io.cameras import write_camera_files
    from ..io.formats import FORMATS, write_splats
    from ..io.ply import write_ply
    from ..render import render_preview

    out.mkdir(parents=True, exist_ok=True)
    splat_file = out / f"gaussians{FORMATS[splat_format].extension}"
    if splat_format == "ply":  # from the covariances, so scales and rotations reproduce them exactly
        write_ply(splat_file, recon.scene)
        written = {"format": "PLY", "quantised": None}
    else:
        written = write_splats(splat_file, recon.scene)
    write_camera_files(out, recon.cameras, recon.scene)
    render_preview(recon.scene, recon.cameras, out / "preview.png")
    report = dict(recon.info)
    if model_load_seconds is not None:
        report.setdefault("timings", {})["model_load_s"] = model_load_seconds
    report.update({"inputs": recon.sources, "poses_given": recon.poses_given,
                   "intrinsics_given": recon.intrinsics_given, "sh_degree": recon.scene.sh_degree,
                   "gaussians_file": {"name": splat_file.name, **written}})
    with atomic_write(out / "report.json", "w") as handle:
        json.dump(report, handle, indent=2)
    return written
