"""The record of a Blender session's scenarios, shared by its two sides.

In Blender (no pytest there): ``ScenarioLog(path)`` runs each decorated function at once,
records its result dict, or its error and traceback, and rewrites ``path`` after each, so
a crash still leaves what ran. In pytest: ``load_results`` and ``checked`` read it back.
"""

from __future__ import annotations

import json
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


def load_results(path: Path, process) -> dict:
    """The recorded scenarios, plus how the process ended (under "_process")."""
    results = json.loads(Path(path).read_text()) if Path(path).exists() else {}
    results["_process"] = {"returncode": process.returncode, "stderr": process.stderr[-4000:]}
    return results


def checked(results: dict, name: str, label: str = "") -> dict:
    """The record of scenario ``name``; fails the test if it did not run or raised."""
    record = results.get(name)
    assert record is not None, f"{label}scenario {name!r} did not run: {results['_process']}"
    assert record["ok"], record.get("traceback") or record.get("error")
    return record


def error_message(call, *args, **kwargs) -> str | None:
    """What ``call`` raised as RuntimeError (how bpy.ops reports an operator's ERROR), or None."""
    try:
        call(*args, **kwargs)
    except RuntimeError as exc:
        return str(exc)
    return None
