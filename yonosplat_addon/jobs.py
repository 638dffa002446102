"""Background jobs: slow work on a background thread, talking to Blender through a queue.

Blender's data may only be touched from the main thread, so the background thread only
computes; it posts ("progress", stage, fraction), then ("done", outcome) or
("error", exception) to a queue that the main thread drains with ``poll``.
``run_here`` / ``run_sync`` run the same code on the calling thread (scripts, background mode).

Every background operator (Reconstruct, Test Connection, Install Dependencies, Download
Official Weights) runs its job through ``JobOperator``: modal with a UI, where a timer
polls the job, the status bar shows its progress and Esc over the area that started it
cancels it (Esc elsewhere stays with the editor under the mouse); to the end on the
calling thread otherwise. Cancelling only asks: the main thread never waits for the
background thread longer than CANCEL_WAIT_S.

At most one reconstruction runs at a time; ``active_job`` is what the Cancel operator
and the panel look at. ``cancel_all`` stops every job still running (the add-on calls it
when it is disabled).
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Callable

from yonosplat.errors import YoNoSplatError

from . import runner

active_job: "ReconstructionJob | None" = None
_running: set["BackgroundJob"] = set()  # jobs started on a background thread and not yet ended
_running_lock = threading.Lock()

CANCEL_WAIT_S = 0.1  # the longest the main thread waits for a cancelled job
# Called as listener(job, stage, fraction) on every progress message, on the thread
# that reports it. Lets scripts and tests follow (and cancel) a run.
progress_listeners: list[Callable] = []


class JobBusyError(YoNoSplatError, RuntimeError):
    """A reconstruction was asked for while another one runs."""


class BackgroundJob:
    """``compute(progress, cancel)`` on a background thread; its result or error reaches the main
    thread through ``poll``. Subclasses say what to compute."""

    thread_name = "yonosplat-job"
    cancellable = True  # whether compute stops when cancel_event is set (Esc is offered)

    def __init__(self, stage: str = "starting"):
        self.cancel_event = threading.Event()
        self.stage = stage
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
        finally:
            with _running_lock:
                _running.discard(self)

    def start(self) -> "BackgroundJob":
        """Start on a background thread (UI mode)."""
        self._thread = threading.Thread(target=self._work, name=self.thread_name, daemon=True)
        with _running_lock:
            _running.add(self)
        self._thread.start()
        return self

    def run_here(self) -> "BackgroundJob":
        """Run on this thread to the end; the result is on ``outcome`` or ``error``."""
        self._work()
        self.poll()
        return self

    def run_sync(self):
        """Run on this thread to the end and return the outcome; raises what the run raised."""
        self.run_here()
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

    def still_running(self) -> bool:
        """Whether the job has not ended yet (main thread: drains its messages). Unlike
        ``finished`` alone, this also sees the end of a job whose operator stopped polling
        it, e.g. one Blender cancelled when a file was opened."""
        return not self.poll()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the background thread ends (used when Blender quits mid-run)."""
        if self._thread is not None:
            self._thread.join(timeout)
        return self.poll()

    @property
    def elapsed(self) -> float:
        return time.monotonic() - self.started_at

    @property
    def stage_text(self) -> str:
        """The stage, or "cancelling" once a cancel was asked for."""
        return "cancelling" if self.cancel_event.is_set() else self.stage

    def status_text(self) -> str:
        """One line for the status bar."""
        return f"{self.stage_text} ({self.elapsed:.0f} s)"


class ReconstructionJob(BackgroundJob):
    """One reconstruction; at most one runs at a time (``active_job``)."""

    thread_name = "yonosplat-reconstruct"

    def __init__(self, request: runner.ReconstructionRequest):
        super().__init__()
        self.request = request
        self.outcome: runner.ReconstructionOutcome | None = None

    def _claim(self) -> None:
        global active_job
        if active_job is not None and active_job.still_running():
            raise JobBusyError("a reconstruction is already running; wait for it or cancel it first")
        active_job = self

    def _report(self, stage: str, fraction: float) -> None:
        super()._report(stage, fraction)
        for listener in list(progress_listeners):
            listener(self, stage, fraction)

    def compute(self, progress, cancel):
        return runner.run_reconstruction(self.request, progress=progress, cancel=cancel)

    def start(self) -> "ReconstructionJob":
        self._claim()
        return super().start()

    def run_here(self) -> "ReconstructionJob":
        self._claim()
        return super().run_here()

    def status_text(self) -> str:
        return f"{self.stage_text} {self.fraction * 100:.0f}%"


class ConnectionJob(BackgroundJob):
    """Test Connection: start (or reach) the backend and ask what it runs on."""

    thread_name = "yonosplat-connection"

    def __init__(self, backend_mode: str, worker_command: str, checkpoint: str | None, preset: str | None,
                 device: str):
        super().__init__("testing the connection")
        self.arguments = (backend_mode, worker_command, checkpoint, preset, device)

    def compute(self, progress, cancel):
        return runner.test_connection(*self.arguments, cancel=cancel)


class DownloadJob(BackgroundJob):
    """Download Official Weights with the backend's downloader."""

    thread_name = "yonosplat-download"
    cancellable = False  # huggingface_hub's download cannot be interrupted

    def __init__(self, model: str):
        super().__init__()
        self.model = model

    def compute(self, progress, cancel):
        from yonosplat.weights import download_official

        return download_official(self.model, progress=progress)


def cancel_active() -> bool:
    """Ask the running reconstruction to stop; False when none runs."""
    if active_job is None or not active_job.still_running():
        return False
    active_job.cancel()
    return True


def cancel_all() -> list["BackgroundJob"]:
    """Ask every job still running on a background thread to stop (a reconstruction, pip, a
    connection test); returns them. A download cannot be interrupted: it runs to its end
    on its daemon thread, and nothing reads its result."""
    with _running_lock:
        jobs = list(_running)
    for job in jobs:
        job.cancel()
    return jobs


class JobOperator:
    """Mixin for an operator that runs a BackgroundJob (put it before bpy.types.Operator).

    ``run_job(context, job, wait)`` runs the job to the end on this thread when ``wait`` is
    set, in background mode or without a window; otherwise modally: a timer polls it, the
    status bar and ``progress`` show how far it is, and Esc cancels it. Either way
    ``job_finished(context, job)`` reports the outcome and returns the operator's result.
    """

    redraw_areas: tuple[str, ...] = ()  # area types that show the job's progress (redrawn on each poll)
    _job: BackgroundJob | None = None
    _timer = None
    _esc_area: tuple[int, int, int, int] | None = None  # (x, y, width, height) in window pixels, where Esc cancels

    def job_finished(self, context, job: BackgroundJob) -> set:
        raise NotImplementedError

    def job_progress(self, context, job: BackgroundJob) -> None:
        """Called on each poll of a modal run, e.g. to copy the progress into the panel."""

    def can_run_modal(self, context) -> bool:
        """Whether a window's event loop will drive the modal handler (not in background mode)."""
        import bpy

        return not bpy.app.background and context.window is not None

    def run_job(self, context, job: BackgroundJob, wait: bool = False) -> set:
        if wait or not self.can_run_modal(context):
            job.run_here()
            return self.job_finished(context, job)
        job.start()
        self._job = job
        area = context.area
        self._esc_area = None if area is None else (area.x, area.y, area.width, area.height)
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.progress_begin(0.0, 1.0)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def escape_cancels(self, event) -> bool:
        """Esc is meant for this job when pressed with the mouse over the area that started it."""
        if event.type != "ESC" or event.value != "PRESS" or not self._job.cancellable or self._esc_area is None:
            return False
        x, y, width, height = self._esc_area
        return x <= event.mouse_x < x + width and y <= event.mouse_y < y + height

    def modal(self, context, event):
        job = self._job
        if self.escape_cancels(event):
            job.cancel()
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        finished = job.poll()
        context.window_manager.progress_update(job.fraction)
        if context.workspace is not None:
            context.workspace.status_text_set(
                f"YoNoSplat: {job.status_text()}"
                + ("  (Esc over the area that started it cancels)" if job.cancellable and self._esc_area else ""))
        self.job_progress(context, job)
        for window in context.window_manager.windows:
            for area in window.screen.areas:
                if area.type in self.redraw_areas:
                    area.tag_redraw()
        if not finished:
            return {"PASS_THROUGH"}
        self._end_modal(context)
        return self.job_finished(context, job)

    def cancel(self, context):
        # Blender is closing the window or file: ask the worker to stop, and do not keep the
        # UI waiting for it; the daemon thread ends by itself and nothing reads its result.
        if self._job is not None:
            self._job.cancel()
            self._job.wait(timeout=CANCEL_WAIT_S)
        self._end_modal(context)

    def _end_modal(self, context) -> None:
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)
