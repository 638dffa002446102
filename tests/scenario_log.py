"""The record of a Blender session's scenarios, shared by its two sides.

In Blender (no pytest there): ``ScenarioLog(path)`` runs each decorated function at once,
records its result dict, or its error and traceback, and rewrites ``path`` after each, so
a crash still leaves what ran. In pytest: ``load_results`` and ``checked`` read it back; a
failed scenario fails with its Blender-side traceback, the file and line that failed first.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
import traceback
from pathlib import Path


class ScenarioLog:
    def __init__(self, path: Path, **header):
        self.path = Path(path)
        self.results = dict(header)

    def __call__(self, name: str):
        def run(fn):
            started = time.perf_counter()
            try:
                record = {"ok": True, **(fn() or {})}
            except BaseException as exc:  # recorded and reported by the pytest side
                record = {"ok": False, "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}
            record["seconds"] = round(time.perf_counter() - started, 2)
            self.results[name] = record
            self.path.write_text(json.dumps(self.results, indent=1, default=str))
            return fn
        return run


class Scenarios(dict):
    """A session's scenario functions by record name, in the order they are defined:
    ``scenario = Scenarios()``, then ``@scenario("name")`` over each; the session's driver
    runs them through a ScenarioLog."""

    def __call__(self, name: str):
        def register(run):
            self[name] = run
            return run
        return register


def load_results(path: Path, process) -> dict:
    """The recorded scenarios, plus how the process ended (under "_process")."""
    results = json.loads(Path(path).read_text()) if Path(path).exists() else {}
    results["_process"] = {"returncode": process.returncode, "stderr": process.stderr[-4000:]}
    return results


def run_session(python: str, session: Path, out: Path, version: str, timeout: float, *session_args) -> dict:
    """Run ``session OUT *session_args`` (a Blender-side script) with Blender ``version``'s Python,
    as a user would: its own user folder, no PYTHONPATH; the recorded scenarios come back."""
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(out / "user"), PYTHONUNBUFFERED="1")
    env.pop("PYTHONPATH", None)
    process = subprocess.run([python, str(session), str(out), *map(str, session_args)],
                             capture_output=True, text=True, timeout=timeout, env=env, cwd=str(session.parent))
    results = load_results(out / "results.json", process)
    results["_out"], results["_version"] = out, version
    return results


def release_scenario(results: dict, name: str) -> dict:
    """``checked`` for a session run by ``run_session``: failures name the release."""
    __tracebackhide__ = True  # pytest points at the test's line, not this one
    return checked(results, name, label=f"Blender {results['_version']}: ")


def checked(results: dict, name: str, label: str = "") -> dict:
    """The record of scenario ``name``; fails the test if it did not run or raised."""
    __tracebackhide__ = True
    record = results.get(name)
    assert record is not None, f"{label}scenario {name!r} did not run: {results['_process']}"
    assert record["ok"], f"{label}scenario {name!r} " + failure_report(record)
    return record


_FRAME = re.compile(r'^  File "(?P<file>[^"]+)", line (?P<line>\d+), in (?P<function>.+)$')


def _frames(traceback_text: str) -> list[tuple[str, str, str, str]]:
    """(file, line, function, source) of each frame of the last exception in a formatted traceback."""
    lines = traceback_text.rsplit("Traceback (most recent call last):", 1)[-1].splitlines()
    frames = []
    for i, line in enumerate(lines):
        match = _FRAME.match(line)
        if match:
            following = lines[i + 1] if i + 1 < len(lines) else ""
            is_source = following.startswith("    ") and not set(following) <= set("^~ ")
            source = following.strip() if is_source else ""
            frames.append((match["file"], match["line"], match["function"], source))
    return frames


def failure_report(record: dict) -> str:
    """A failed record told from its failing line: where in the scenario's own file it failed
    (the innermost frame there), the error, where it was raised if elsewhere, then the traceback."""
    error, text = record.get("error", "?").rstrip(), record.get("traceback") or ""
    frames = [frame for frame in _frames(text) if Path(frame[0]).name != Path(__file__).name]
    if not frames:
        return f"failed: {error}\n{text}".rstrip()
    failing = [frame for frame in frames if frame[0] == frames[0][0]][-1]

    def where(frame):
        file, line, function, source = frame
        return f"{file}:{line}, in {function}" + (f"\n    {source}" if source else "")

    raised = "" if frames[-1] == failing else f"\nraised at {where(frames[-1])}"
    return f"failed at {where(failing)}\n{error}{raised}\n\nBlender-side traceback:\n{text}".rstrip()


def error_message(call, *args, **kwargs) -> str | None:
    """What ``call`` raised as RuntimeError (how bpy.ops reports an operator's ERROR), or None."""
    try:
        call(*args, **kwargs)
    except RuntimeError as exc:
        return str(exc)
    return None
