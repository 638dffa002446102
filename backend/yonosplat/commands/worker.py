"""`yonosplat worker`: serve reconstructions over stdin/stdout for the Blender add-on.

Started by the add-on (or any WorkerClient), locally or on a GPU host through a command
such as ``ssh gpu-box /opt/venv/bin/yonosplat worker``. It opens no network port.
"""

from __future__ import annotations

import argparse
import sys


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "worker",
        help="serve reconstructions over stdin/stdout (for the Blender add-on, locally or over ssh)",
        description=(
            "Keep a model loaded and serve reconstruct requests over stdin/stdout with the yonosplat "
            "worker protocol (binary frames). Not for interactive use: the Blender add-on or "
            "yonosplat.worker.client.WorkerClient starts it. Log output goes to stderr."
        ),
    )
    add_arguments(parser)
    parser.set_defaults(func=run)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The worker's options (shared with `python -m yonosplat.worker`)."""
    parser.add_argument("--checkpoint", default=None, help="model checkpoint (default: the bundled model)")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:N or mps (default: auto)")
    parser.add_argument("--preset", default=None, help="an untrained seeded network of this size, e.g. tiny (tests)")
    parser.add_argument("--dtype", default="auto", choices=["auto", "fp32", "bf16", "int8"],
                        help="precision the model is loaded in (default auto: bf16 where the hardware multiplies "
                             "bf16 natively, else fp32; int8: the transformer layers quantised, CPU only)")


def run(args: argparse.Namespace) -> int:
    if sys.stdin.isatty() or sys.stdout.isatty():
        print(
            "yonosplat worker: speaks a binary protocol on stdin/stdout and is meant to be started by the "
            "Blender add-on or WorkerClient, not run in a terminal",
            file=sys.stderr,
        )
    from yonosplat.worker.server import serve_stdio

    return serve_stdio(checkpoint=args.checkpoint, device=args.device, preset=args.preset, dtype=args.dtype)
