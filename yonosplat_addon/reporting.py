"""How the operators report a failure: one line for what the user can fix, a bug report otherwise.

The backend's own errors (``yonosplat.errors``: bad input, an unusable checkpoint, a worker
that failed) and OSError (a path the user chose) carry a message meant for the user: it
becomes one ERROR line. Anything else is a bug in the add-on or the backend: a short
"internal error" line, with the traceback printed to the system console.
"""

from __future__ import annotations

import traceback

from yonosplat.errors import Cancelled, YoNoSplatError

USER_ERRORS = (YoNoSplatError, OSError)


def error_text(exc: BaseException) -> str:
    """The message without Python's decoration ("[Errno 21] ..." and a repeated file name)."""
    if isinstance(exc, OSError) and exc.strerror:
        named = exc.filename is None or str(exc.filename) in exc.strerror
        return exc.strerror if named else f"{exc.filename}: {exc.strerror}"
    return str(exc) or type(exc).__name__


def failure(exc: BaseException) -> tuple[str, str]:
    """(report level, one-line message) for a failed run; a bug's traceback goes to the console."""
    if isinstance(exc, Cancelled):
        return "WARNING", error_text(exc)
    if isinstance(exc, USER_ERRORS):
        return "ERROR", error_text(exc)
    traceback.print_exception(exc)  # the exception may come from a worker thread: print its own traceback
    return "ERROR", (f"internal error (a bug, please report it): {type(exc).__name__}: {str(exc)[:200]}; "
                     "the traceback is in the system console")


def report_failure(operator, exc: BaseException, what: str = "") -> set:
    """Report ``exc`` on ``operator``, after ``what`` failed if given; returns {"CANCELLED"}."""
    level, message = failure(exc)
    operator.report({level}, f"YoNoSplat: {what}: {message}" if what else f"YoNoSplat: {message}")
    return {"CANCELLED"}
