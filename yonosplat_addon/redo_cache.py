"""The last reconstruction's network result, kept so that Redo rebuilds instead of rerunning.

Blender's *Adjust Last Operation* panel undoes an operator and calls its ``execute()``
again, on the main thread. For Reconstruct that would run the network again and freeze
the UI. The operator therefore offers only the options that change how the result is
built (splat style, preview density, Z-up, prune threshold) in that panel, keeps the
network's unpruned result here and records its id on itself (``kept_result``): a redo
rebuilds that result or, when it is no longer kept, says so; it never runs the network.

The result is also found by a key of everything that decides it (the inputs as they are
on disk: paths, sizes, modification times; the known cameras; the model file and how it
runs), so that the same run again rebuilds too.

One result is kept (the last one that was built); a failed or cancelled run leaves it.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from yonosplat.weights import default_checkpoint

from . import runner

_last: tuple[str, tuple, runner.ReconstructionOutcome] | None = None  # (id, key, outcome)
_count = 0

def _stat_key(path: str) -> tuple:
    try:
        info = os.stat(path)
    except OSError:
        return (path, None)
    return (path, info.st_size, info.st_mtime_ns)


def _input_key(path: str) -> tuple:
    """A file by its size and time; a folder by those of every entry in it."""
    if os.path.isdir(path):
        try:
            entries = sorted(os.scandir(path), key=lambda entry: entry.name)
        except OSError:
            return (path, None)
        return (path, tuple(_stat_key(entry.path) for entry in entries if entry.is_file()))
    return _stat_key(path)


def _camera_key(camera) -> tuple:
    """A known camera (a scene snapshot or one read from a file) by all its fields."""
    if dataclasses.is_dataclass(camera):
        return tuple(np.asarray(value).tobytes() if isinstance(value, np.ndarray) else value
                     for value in dataclasses.astuple(camera))
    return (camera.name, np.asarray(camera.c2w(), dtype=np.float64).tobytes(),
            np.asarray(camera.intrinsics(1000, 1000), dtype=np.float64).tobytes())


def key_for(request: runner.ReconstructionRequest) -> tuple:
    """Everything that decides the network's result (the prune threshold does not: it is applied after)."""
    fields = {field.name: getattr(request, field.name) for field in dataclasses.fields(request)}
    fields.pop("prune_threshold")
    fields["inputs"] = tuple(_input_key(path) for path in request.inputs)
    fields["known_cameras"] = tuple(_camera_key(camera) for camera in request.known_cameras)
    # No checkpoint means the official weights once downloaded, else the bundled model.
    fields["checkpoint"] = _stat_key(str(request.checkpoint or default_checkpoint()))
    return tuple(sorted(fields.items()))


def remember(request: runner.ReconstructionRequest, outcome: runner.ReconstructionOutcome) -> str:
    """Keep ``outcome`` (in place of the last one); returns its id for the operator to record."""
    global _last, _count
    _count += 1
    _last = (f"result-{os.getpid()}-{_count}", key_for(request), outcome)
    return _last[0]


def recall(request: runner.ReconstructionRequest) -> tuple[str, runner.ReconstructionOutcome] | None:
    """(id, the kept result) when ``request`` would compute the same one, else None."""
    if _last is None or _last[1] != key_for(request):
        return None
    return _last[0], _last[2]


def kept(result_id: str) -> runner.ReconstructionOutcome | None:
    """The kept result of that id, or None once another one took its place."""
    return _last[2] if _last is not None and _last[0] == result_id else None


def clear() -> None:
    global _last
    _last = None
