"""The `yonosplat` command line: one sub-command per module in yonosplat.commands.

Each command module defines ``register(subparsers)`` which adds its parser and sets
``func`` to a callable taking the parsed arguments and returning an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from . import __version__
from .errors import Cancelled, YoNoSplatError

# Order is the order shown in --help.
COMMAND_MODULES = [
    "reconstruct",
    "demo",
    "download_weights",
    "train",
    "worker",
    "make_data",
    "evaluate",
    "render",
]


class UserError(Exception):
    """An error caused by the user's input: printed without a traceback."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="yonosplat", description="YoNoSplat: feedforward 3D Gaussian splatting from posed or unposed images.")
    parser.add_argument("--version", action="version", version=f"yonosplat {__version__}")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"yonosplat.commands.{name}").register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except Cancelled:
        print(f"yonosplat {args.command}: cancelled", file=sys.stderr)
        return 130
    except (UserError, YoNoSplatError, FileNotFoundError, ValueError, PermissionError) as exc:
        print(f"yonosplat {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"yonosplat {args.command}: cancelled", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
