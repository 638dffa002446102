"""Exceptions that carry a message meant for the user: what went wrong, with which
input, and what to do about it.

These are the only user-facing errors. The edges (yonosplat.cli and the worker) show a
YoNoSplatError as a plain message; any other exception, a bare ValueError included, is
treated as a bug and reported with its traceback on request.
"""


class YoNoSplatError(Exception):
    """Base class of the project's own errors."""


class InputError(YoNoSplatError, ValueError):
    """Unusable input: bad arguments or options, unreadable images, unknown formats,
    impossible camera data, a device this machine lacks.

    Also a ValueError, so callers of the Python API may catch either."""


class CheckpointError(YoNoSplatError):
    """A checkpoint that is missing, corrupt, unsafe to load or of another architecture."""


class Cancelled(YoNoSplatError):
    """The caller asked to stop (cancel event set); nothing was written."""


def stop_if_cancelled(cancel, what: str) -> None:
    """Raise Cancelled("<what> cancelled") once ``cancel`` (a threading.Event or None) is set."""
    if cancel is not None and cancel.is_set():
        raise Cancelled(f"{what} cancelled")


def one_line(text: str) -> str:
    """A message as the one line the edges promise: a message of several lines (a log's tail,
    a list of problems) has its lines joined with " | "."""
    return " | ".join(line.strip() for line in str(text).splitlines() if line.strip())
