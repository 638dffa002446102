"""`yonosplat download-weights`: fetch the authors' released checkpoints."""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    from ..weights import OFFICIAL_FILES, weights_dir

    p = subparsers.add_parser("download-weights", help="download the official YoNoSplat checkpoints",
                              description="Fetch the authors' weights (botaoye/YoNoSplat on Hugging Face, "
                                          "CC BY-NC 4.0) into the weights folder.")
    p.add_argument("--name", choices=sorted(OFFICIAL_FILES), default="re10k", help="which model (default re10k)")
    p.add_argument("--dir", default=None, help=f"target folder (default {weights_dir()})")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..weights import download_official

    print(download_official(args.name, args.dir))
    return 0
