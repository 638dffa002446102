"""`yonosplat train`: train or fine-tune a YoNoSplat network on RE10K-style chunks and
nerfstudio/DL3DV folders. Under `torchrun --nproc_per_node=N` it trains data-parallel."""

from __future__ import annotations

import argparse
import dataclasses
import os


def _height_width(text: str) -> tuple[int, int]:
    """'224' or '224x280' (height x width) -> (H, W)."""
    try:
        parts = [int(p) for p in text.lower().split("x")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--image-size {text!r}: give H or HxW in pixels, e.g. 224 or 224x280") from None
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or min(parts) < 14:
        raise argparse.ArgumentTypeError(f"--image-size {text!r}: give H or HxW, each at least 14 pixels")
    return parts[0], parts[1]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train",
        help="train or fine-tune a network (also under torchrun for several processes)",
        description=__doc__,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    g = p.add_argument_group("run")
    g.add_argument("--preset", help="network size for a fresh network (tiny, compact, small, official)")
    g.add_argument("--data", nargs="+", metavar="DIR", default=[], help="dataset folders (RE10K chunks or transforms.json scenes)")
    g.add_argument("--steps", type=int, required=True, help="total optimizer steps of the run")
    g.add_argument("--stop-at", type=int, default=None, metavar="STEP",
                   help="end this invocation at STEP (saved; continue with --resume); the schedule still spans --steps")
    g.add_argument("--out", required=True, metavar="RUN", help="run folder for checkpoints, metrics and renders")
    g.add_argument("--init", metavar="CKPT", help="start from these weights (official .ckpt or our .safetensors)")
    g.add_argument("--resume", action="store_true", help="continue the run in --out from its last saved step")
    g.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--workers", type=int, default=0, help="data-loading worker processes")
    g.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads per process (on a busy machine 1 can be many times faster than 2)")
    g = p.add_argument_group("data sampling")
    g.add_argument("--batch-size", type=int, default=1, help="scenes per step and process")
    g.add_argument("--min-views", type=int, default=2, help="fewest context views per step")
    g.add_argument("--max-views", type=int, default=32, help="most context views per step")
    g.add_argument("--targets", type=int, default=4, help="target views rendered per scene")
    g.add_argument("--min-gap", type=int, default=None, help="fewest frames spanned by the context views (default: the dataset's)")
    g.add_argument("--max-gap", type=int, default=None, help="most frames spanned by the context views")
    g.add_argument("--flip", type=float, default=0.5, help="probability of a horizontal flip per scene")
    g.add_argument("--image-size", type=_height_width, default=None, metavar="HxW", help="training resolution (default: the preset's)")
    g = p.add_argument_group("optimisation")
    g.add_argument("--lr", type=float, default=2e-4, help="learning rate of the heads")
    g.add_argument("--backbone-lr-mult", type=float, default=0.1, help="learning-rate factor of the pretrained encoder/decoder")
    g.add_argument("--weight-decay", type=float, default=0.05)
    g.add_argument("--warmup", type=int, default=1000, help="linear warm-up steps before the cosine decay")
    g.add_argument("--clip", type=float, default=0.5, help="gradient-norm clip (0 = off)")
    g.add_argument("--dtype", choices=["auto", "bf16", "fp32"], default="auto",
                   help="autocast precision of the transformer (auto: bf16 where the hardware has native bf16; "
                        "int8 is for reconstruct only)")
    g.add_argument("--checkpointing", action="store_true", help="gradient checkpointing (saves GPU memory)")
    g.add_argument("--no-lpips", dest="lpips", action="store_false", help="leave out the LPIPS loss even if its weights exist")
    g.add_argument("--pose-weight", type=float, default=0.1, help="weight of the relative-pose loss")
    g.add_argument("--depth-weight", type=float, default=0.0,
                   help="weight of a point-map loss on data with depth maps (not in the paper; 0 = off)")
    g.add_argument("--geometry-only", action="store_true",
                   help="render nothing: train only the pose, intrinsics and point-map losses (a fast geometry "
                        "warm-up for a network without pretrained weights; follow it with a normal run via --init)")
    g = p.add_argument_group("mix-forcing (ground-truth vs predicted context poses)")
    g.add_argument("--t-start", type=int, default=None, help="step where the ground-truth share starts to fall (default: steps*80/150, as in the paper)")
    g.add_argument("--t-end", type=int, default=None, help="step where it reaches --gt-final (default: steps*100/150)")
    g.add_argument("--gt-final", type=float, default=0.9, help="final probability of using ground-truth poses")
    g.add_argument("--intrinsics-dropout", type=float, default=0.0, help="share of steps trained without given intrinsics")
    g = p.add_argument_group("logging")
    g.add_argument("--log-every", type=int, default=10, help="steps per metrics.jsonl row")
    g.add_argument("--val-every", type=int, default=0, help="steps between validation grids (0 = at the end only)")
    g.add_argument("--save-every", type=int, default=500, help="steps between checkpoints (and always at the end)")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..errors import InputError
    from ..train.loop import TrainSettings, train

    # Every option is named like its TrainSettings field.
    from ..io.output_set import check_writable

    check_writable(args.out)  # the run folder grows during training (and --resume continues it)
    fields = {f.name for f in dataclasses.fields(TrainSettings)}
    settings = TrainSettings(**{k: v for k, v in vars(args).items() if k in fields})
    settings.data = list(settings.data)
    if not settings.data and not settings.resume:
        raise InputError("--data: give at least one dataset folder (RE10K chunks or transforms.json scenes)")
    result = train(settings, progress=not args.quiet)
    if os.environ.get("RANK", "0") != "0":  # under torchrun only rank 0 reports
        return 0
    row = result.last_row
    summary = f"loss {row['loss']:.4f}, psnr {row.get('psnr', float('nan')):.2f} dB" if row else "no new steps"
    print(f"trained steps {result.start_step}..{result.final_step} in {result.seconds:.1f} s ({summary}); run folder {result.run_dir}")
    return 0
