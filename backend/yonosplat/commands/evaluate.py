"""`yonosplat eval`: the paper's evaluation over RE10K-style chunks and an evaluation index."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..options import RANGES


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "eval", help="novel-view and pose metrics over a dataset, as in the paper",
        description="Evaluate a model on RE10K-style chunks (DIR/test/*.torch + index.json, or a folder of chunks) "
                    "with an evaluation index {scene: {\"context\": [...], \"target\": [...]}}. Writes "
                    "OUT/metrics.json, OUT/table.md and, with --save-images, OUT/<scene>/<target frame>.png.")
    p.add_argument("--data", required=True, type=Path, help="dataset folder (with test/ or the chunks themselves)")
    p.add_argument("--index", required=True, type=Path, help="evaluation index JSON")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    poses = p.add_mutually_exclusive_group()
    poses.add_argument("--pose-free", dest="pose_free", action="store_true", default=True,
                       help="predict the context poses; align target poses photometrically (default)")
    poses.add_argument("--given-poses", dest="pose_free", action="store_false",
                       help="give the network the ground-truth context poses; render targets at their true poses")
    intrinsics = p.add_mutually_exclusive_group()
    intrinsics.add_argument("--given-intrinsics", dest="given_intrinsics", action="store_true", default=True,
                            help="give the network the dataset intrinsics (default)")
    intrinsics.add_argument("--predicted-intrinsics", dest="given_intrinsics", action="store_false",
                            help="let the network predict the context focal length (targets are still rendered "
                                 "with the dataset intrinsics, as in the official test code)")
    p.add_argument("--align-steps", type=RANGES["align_steps"].argparse_type, default=100,
                   help="Adam steps of target-pose alignment (pose-free; 100)")
    p.add_argument("--align-lpips", type=RANGES["align_lpips"].argparse_type, default=None, metavar="WEIGHT",
                   help="weight of LPIPS beside MSE in the alignment and post-optimisation loss (default: 0.05, the "
                        "training loss, when the LPIPS weights are available, else 0)")
    p.add_argument("--rescale-targets", action="store_true",
                   help="pose-free: scale the normalised target start poses to the predicted context baseline")
    p.add_argument("--post-opt-steps", type=RANGES["post_opt_steps"].argparse_type, default=0,
                   help="post-optimise context poses, means and colours for this many steps first (paper: 200)")
    p.add_argument("--pose-protocol", default="noposplat", choices=["noposplat", "vggt"],
                   help="pose AUC: each view against view 0 (noposplat) or all pairs (vggt)")
    p.add_argument("--save-images", action="store_true", help="write every rendered target as a PNG")
    p.add_argument("--limit", type=RANGES["limit"].argparse_type, default=None,
                   help="evaluate only the first N scenes")
    p.add_argument("--split", default="test", help="sub-folder of --data holding the chunks, if any (default test)")
    p.add_argument("--lpips-weights", default=None,
                   help="torchvision's vgg16-397923af.pth for LPIPS (default: the torch hub cache)")
    p.add_argument("--download-lpips", action="store_true",
                   help="download the VGG16 trunk for LPIPS if it is not in the torch hub cache")
    from .reconstruct import add_model_arguments

    add_model_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..api import load_model
    from ..errors import InputError
    from ..evaluation.novel_views import EvalSettings, run_evaluation
    from ..precision import resolve_device
    from ._progress import progress_bar

    for name in ("align_steps", "post_opt_steps", "align_lpips"):
        if (getattr(args, name) or 0) < 0:
            raise InputError(f"--{name.replace('_', '-')} must be 0 or more, got {getattr(args, name)}")
    if args.limit is not None and args.limit < 1:
        raise InputError(f"--limit must be at least 1, got {args.limit}")
    settings = EvalSettings(
        pose_free=args.pose_free, given_intrinsics=args.given_intrinsics, align_steps=args.align_steps,
        align_lpips_weight=args.align_lpips, post_opt_steps=args.post_opt_steps, pose_protocol=args.pose_protocol,
        rescale_targets=args.rescale_targets, save_images=args.save_images, limit=args.limit, dtype=args.dtype,
        split=args.split,
    )
    from ..io.output_set import check_writable

    # metrics.json is rewritten after every scene so an interrupted run keeps what it finished:
    # the folder is checked first, not replaced as a set.
    check_writable(args.out)
    # --dtype reaches the loader too, as in `reconstruct`: int8 and bf16 weights are chosen there.
    model = load_model(args.checkpoint, device=args.device, preset=args.preset, trust_checkpoint=args.trust_checkpoint,
                       dtype=args.dtype)
    if not model.info.get("trained", False):
        print(f"warning: the model '{model.info['name']}' is untrained; its metrics mean nothing")
    with progress_bar("eval") as update:
        document = run_evaluation(model, args.data, args.index, args.out, settings, device=resolve_device(args.device),
                                  lpips_path=args.lpips_weights, allow_download=args.download_lpips, progress=update)
    mean = document["mean"]

    def show(value, digits=3):
        return "n/a" if value is None else f"{value:.{digits}f}"

    print(f"{mean['scenes']} scenes, {mean['targets']} targets: PSNR {show(mean['psnr'], 2)}  SSIM {show(mean['ssim'])}"
          f"  LPIPS {show(mean['lpips'])}  AUC@5/10/20 {show(mean['auc@5'])}/{show(mean['auc@10'])}/"
          f"{show(mean['auc@20'])} -> {args.out}")
    if mean.get("lpips_unavailable"):
        print(f"LPIPS not computed: {mean['lpips_unavailable']}")
    return 0
