"""How the add-on's operators report failures (reporting.py; pure Python, no Blender)."""

from __future__ import annotations

from yonosplat.errors import Cancelled, CheckpointError, InputError

from yonosplat_addon import reporting


class FakeOperator:
    def __init__(self):
        self.reports = []

    def report(self, level, message):
        self.reports.append((sorted(level), message))


def test_the_users_mistakes_are_one_error_line(capsys):
    assert reporting.failure(InputError("image view_9.png is not an image")) == (
        "ERROR", "image view_9.png is not an image")
    assert reporting.failure(CheckpointError("model.ckpt is corrupt"))[0] == "ERROR"
    missing = FileNotFoundError(2, "No such file or directory", "/x/in.ply")
    assert reporting.failure(missing) == ("ERROR", "/x/in.ply: No such file or directory")
    assert reporting.failure(Cancelled("reconstruction cancelled")) == ("WARNING", "reconstruction cancelled")
    assert "Traceback" not in capsys.readouterr().err


def test_a_bug_is_reported_short_with_its_traceback_in_the_console(capsys):
    try:
        {}["missing"]
    except KeyError as exc:
        error = exc
    op = FakeOperator()
    assert reporting.report_failure(op, error, "cannot import x.ply") == {"CANCELLED"}
    [(level, message)] = op.reports
    assert level == ["ERROR"]
    assert message.startswith("YoNoSplat: cannot import x.ply: internal error (a bug, please report it): KeyError")
    assert "\n" not in message
    err = capsys.readouterr().err
    assert "Traceback" in err and "KeyError" in err
