"""Background jobs: backend work on a worker thread, talking to Blender through a queue.

Blender's data may only be touched from the main thread, so the worker thread only
computes; it posts ("progress", stage, fraction), then ("done", outcome) or
("error", exception) to a queue that the modal operator's timer drains with ``poll``.
In background mode ``run_sync`` runs the same code on the calling thread.

At most one reconstruction runs at a time; ``active_job`` is what the Cancel operator
and the panel look at. ``ConnectionJob`` is Test Connection on the same machinery.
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


class BackgroundJob:
    """``compute(progress, cancel)`` on a worker thread; its result or error reaches the main
    thread through ``poll``. Subclasses say what to compute."""

    thread_name = "yonosplat-job"

    def __init__(self):
        self.cancel_event = threading.Event()
        self.stage = "starting"
        self.fraction = 0.0
        self.outcome = None
        self.error: BaseException | None = None
        self.finished = False
        self.started_at = time.monotonic()
        self._queue: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None

    def compute(self, progress: Callable[[str, float], None], cancel: threading.Event):
        raise NotImplementedError

    # ---------------------------------------------------------------- lifecycle
    def _report(self, stage: str, fraction: float) -> None:
        self._queue.put(("progress", stage, float(fraction)))

    def _work(self) -> None:
        try:
            outcome = self.compute(self._report, self.cancel_event)
        except BaseException as exc:  # handed to the main thread, which reports it
            self._queue.put(("error", exc))
        else:
            self._queue.put(("done", outcome))

    def start(self) -> "BackgroundJob":
        """Start on a worker thread (UI mode)."""
        self._thread = threading.Thread(target=self._work, name=self.thread_name, daemon=True)
        self._thread.start()
        return self

    def run_sync(self):
        """Run on this thread to the end (background mode); raises what the run raised."""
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


class ReconstructionJob(BackgroundJob):
    """One reconstruction; at most one runs at a time (``active_job``)."""

    thread_name = "yonosplat-reconstruct"

    def __init__(self, request: runner.ReconstructionRequest):
        super().__init__()
        self.request = request
        self.outcome: runner.ReconstructionOutcome | None = None

    def _claim(self) -> None:
        global active_job
        if active_job is not None and not active_job.finished:
            raise JobBusyError("a reconstruction is already running; wait for it or cancel it first")
        active_job = self

    def _report(self, stage: str, fraction: float) -> None:
        super()._report(stage, fraction)
        for listener in list(progress_listeners):
            listener(self, stage, fraction)

    def compute(self, progress, cancel):
        return runner.run(self.request, progress=progress, cancel=cancel)

    def start(self) -> "ReconstructionJob":
        self._claim()
        return super().start()

    def run_sync(self) -> runner.ReconstructionOutcome:
        self._claim()
        return super().run_sync()


class ConnectionJob(BackgroundJob):
    """Test Connection: start (or reach) the backend and ask what it runs on."""

    thread_name = "yonosplat-connection"

    def __init__(self, backend_mode: str, worker_command: str, checkpoint: str | None, preset: str | None,
                 device: str):
        super().__init__()
        self.arguments = (backend_mode, worker_command, checkpoint, preset, device)

    def compute(self, progress, cancel):
        return runner.test_connection(*self.arguments, cancel=cancel)


def cancel_active() -> bool:
    """Ask the running job to stop; False when nothing runs."""
    if active_job is None or active_job.finished:
        return False
    active_job.cancel()
    return True
