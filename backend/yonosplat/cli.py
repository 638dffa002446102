"""The `yonosplat` command line: one sub-command per module in yonosplat.commands.

Each command module defines ``register(subparsers)`` which adds its parser and sets
``func`` to a callable taking the parsed arguments and returning an exit code.

Errors are sorted here, once: a YoNoSplatError (InputError, CheckpointError, ...) or an
OSError is the user's to fix and prints as one "error:" line (exit 2); anything else,
plain ValueError included, is a bug and prints as an internal error (exit 1).
"""

from __future__ import annotations

import argparse
import errno
import importlib
import sys
import traceback
import warnings

from . import __version__
from .allocator import keep_freed_memory
from .errors import Cancelled, YoNoSplatError, one_line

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
    "convert",
    "filter",
]


class _Parser(argparse.ArgumentParser):
    """Usage mistakes print as one line, like every other error (the usage is in --help)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}; see {self.prog} --help\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="yonosplat", description="YoNoSplat: feedforward 3D Gaussian splatting from posed or unposed images.")
    parser.add_argument("--version", action="version", version=f"yonosplat {__version__}")
    parser.add_argument("--debug", action="store_true", help="show the full traceback of an internal error")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"yonosplat.commands.{name}").register(subparsers)
    for command in subparsers.choices.values():  # --debug also after the command, where users put it
        command.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                             help="show the full traceback of an internal error")
    return parser


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"warning: {message}", file=sys.stderr)  # no source line: the user did nothing wrong in it


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    warnings.showwarning = _one_line_warning
    keep_freed_memory()  # this process is ours: big per-step arrays are reused, not re-faulted
    try:
        return int(args.func(args) or 0)
    except Cancelled:
        print(f"yonosplat {args.command}: cancelled", file=sys.stderr)
        return 130
    except YoNoSplatError as exc:
        print(f"yonosplat {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"yonosplat {args.command}: error: {one_line(os_error_text(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"yonosplat {args.command}: cancelled", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: one line, the traceback on request
        if out_of_memory(exc):  # not a bug: the inputs asked for more memory than there is
            print(f"yonosplat {args.command}: error: out of memory ({one_line(exc)[:200]}); use fewer or smaller "
                  f"inputs, or a machine with more memory", file=sys.stderr)
            return 2
        if args.debug:
            traceback.print_exc()
        print(f"yonosplat {args.command}: internal error (a bug, please report it): {type(exc).__name__}: "
              f"{one_line(exc)}"
              + ("" if args.debug else "; rerun with --debug for the traceback"), file=sys.stderr)
        return 1


def out_of_memory(exc: BaseException) -> bool:
    """A failed allocation: Python's MemoryError, or PyTorch's on the CPU or a GPU."""
    return isinstance(exc, MemoryError) or type(exc).__name__ == "OutOfMemoryError" or (
        isinstance(exc, RuntimeError) and "can't allocate memory" in str(exc))


def os_error_text(exc: OSError) -> str:
    """One line: the path, what the system said, and what to do."""
    path = exc.filename if exc.filename is not None else ""
    reason = exc.strerror or str(exc)
    if isinstance(exc, FileNotFoundError):
        advice = "check the path"
    elif isinstance(exc, (PermissionError, IsADirectoryError, NotADirectoryError, FileExistsError)):
        advice = "choose another path, or fix the permissions or the file that is in the way"
    elif exc.errno == errno.EROFS:
        advice = "the file system is read-only; choose a writable folder"
    elif exc.errno == errno.ENOSPC:
        advice = "the disk is full; free some space or choose another disk"
    else:
        advice = "check the path and the disk"
    return f"{path}: {reason}; {advice}" if path else f"{reason}; {advice}"


if __name__ == "__main__":
    sys.exit(main())
