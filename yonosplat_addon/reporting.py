"""How the operators report a failure: one line for what the user can fix, a bug report otherwise.

The backend's own errors (``yonosplat.errors``: bad input, an unusable checkpoint, a worker
that failed) and OSError (a path the user chose) carry a message meant for the user: it
becomes one ERROR line. Anything else is a bug in the add-on or the backend: a short
"internal error" line, with the traceback printed to the system console.
"""

from __future__ import annotations

import traceback

from yonosplat.errors import Cancelled, YoNoSplatError, one_line
from yonosplat.options import in_addon_words

USER_ERRORS = (YoNoSplatError, OSError)


def error_text(exc: BaseException) -> str:
    """The message without Python's decoration ("[Errno 21] ..." and a repeated file name)."""
    if isinstance(exc, OSError) and exc.strerror:
        named = exc.filename is None or str(exc.filename) in exc.strerror
        return exc.strerror if named else f"{exc.filename}: {exc.strerror}"
    return str(exc) or type(exc).__name__


def failure(exc: BaseException, in_panel_words: bool = True) -> tuple[str, str]:
    """(report level, one-line message) for a failed run; a bug's traceback goes to the console.

    The backend's messages quote command-line flags ("--views"); in the panel they name its
    fields instead ("Views"), unless ``in_panel_words`` is off (the batch command has flags)."""
    words = (lambda text: in_addon_words(one_line(text))) if in_panel_words else one_line
    if isinstance(exc, Cancelled):
        return "WARNING", words(error_text(exc))
    if isinstance(exc, USER_ERRORS):
        return "ERROR", words(error_text(exc))
    traceback.print_exception(exc)  # the exception may come from a background thread: print its own traceback
    return "ERROR", (f"internal error (a bug, please report it): {type(exc).__name__}: {one_line(exc)[:200]}; "
                     "the traceback is in the system console")


def report_failure(operator, exc: BaseException, what: str = "") -> set:
    """Report ``exc`` on ``operator``, after ``what`` failed if given; returns {"CANCELLED"}."""
    level, message = failure(exc)
    operator.report({level}, f"YoNoSplat: {what}: {message}" if what else f"YoNoSplat: {message}")
    return {"CANCELLED"}
