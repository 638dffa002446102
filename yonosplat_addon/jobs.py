"""A reconstruction job: the runner on a worker thread, talking to Blender through a queue.

Blender's data may only be touched from the main thread, so the worker thread only
computes; it posts ("progress", stage, fraction), then ("done", outcome) or
("error", exception) to a queue that the modal operator's timer drains with ``poll``.
In background mode ``run_sync`` runs the same code on the calling thread.

At most one job runs at a time; ``active_job`` is what the Cancel operator and the
panel look at.
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Callable

from . import runner

active_job: "ReconstructionJob | None" = None

# Called as listener(job, stage, fraction) on every progress message, on the thread
# that reports it. Lets scripts and tests follow (and cancel) a run.
progress_listeners: list[Callable] = []


class JobBusyError(RuntimeError):
    pass


class ReconstructionJob:
    def __init__(self, request: runner.ReconstructionRequest):
        self.request = request
        self.cancel_event = threading.Event()
        self.stage = "starting"
        self.fraction = 0.0
        self.outcome: runner.ReconstructionOutcome | None = None
        self.error: BaseException | None = None
        self.finished = False
        self.started_at = time.monotonic()
        self._queue: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None

    # ---------------------------------------------------------------- lifecycle
    def _claim(self) -> None:
        global active_job
        if active_job is not None and not active_job.finished:
            raise JobBusyError("a reconstruction is already running; wait for it or cancel it first")
        active_job = self

    def _report(self, stage: str, fraction: float) -> None:
        self._queue.put(("progress", stage, float(fraction)))
        for listener in list(progress_listeners):
            listener(self, stage, fraction)

    def _work(self) -> None:
        try:
            outcome = runner.run(self.request, progress=self._report, cancel=self.cancel_event)
        except BaseException as exc:  # handed to the main thread, which reports it
            self._queue.put(("error", exc))
        else:
            self._queue.put(("done", outcome))

    def start(self) -> None:
        """Start on a worker thread (UI mode)."""
        self._claim()
        self._thread = threading.Thread(target=self._work, name="yonosplat-reconstruct", daemon=True)
        self._thread.start()

    def run_sync(self) -> runner.ReconstructionOutcome:
        """Run on this thread to the end (background mode); raises what the run raised."""
        self._claim()
        self._work()
        self.poll()
        if self.error is not None:
            raise self.error
        return self.outcome

    def cancel(self) -> None:
        self.cancel_event.set()

    # ---------------------------------------------------------------- main thread
    def poll(self) -> bool:
        """Drain the queue; True once the job has finished (``outcome`` or ``error`` set)."""
        while True:
            try:
                message = self._queue.get_nowait()
            except queue.Empty:
                break
            kind = message[0]
            if kind == "progress":
                self.stage, self.fraction = message[1], message[2]
            elif kind == "done":
                self.outcome, self.finished, self.fraction = message[1], True, 1.0
            else:
                self.error, self.finished = message[1], True
        return self.finished

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the worker thread ends (used when Blender quits mid-run)."""
        if self._thread is not None:
            self._thread.join(timeout)
        return self.poll()

    @property
    def elapsed(self) -> float:
        return time.monotonic() - self.started_at


def cancel_active() -> bool:
    """Ask the running job to stop; False when nothing runs."""
    if active_job is None or active_job.finished:
        return False
    active_job.cancel()
    return True
