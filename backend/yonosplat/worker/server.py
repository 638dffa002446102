"""The long-lived worker: keeps a model loaded and serves requests on stdin/stdout.

The main thread only reads frames, so a cancel arrives while a reconstruction runs on
a job thread; a heartbeat thread sends a frame every ``heartbeat_interval`` seconds while
a job is busy, so the client can tell a slow worker from a hung one. One job at a time.

stdout belongs to the protocol: ``serve_stdio`` keeps a duplicate of the real stdout for
the frames and points file descriptor 1 (and sys.stdout) at stderr, so stray prints and
library output land in the log instead of corrupting the stream. Likewise stdin is
duplicated and fd 0 pointed at the null device. No network port is ever opened.
"""

from __future__ import annotations

import os
import platform
import socket
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, BinaryIO, Callable

from .. import __version__
from ..errors import Cancelled, CheckpointError, InputError, YoNoSplatError
from ..io.images import load_image_bytes
from ..options import RANGES
from . import protocol
from .protocol import MalformedMessage, Message, ProtocolError, ProtocolVersionError

# Options of a reconstruct request, passed on to yonosplat.reconstruct (plus our own).
RECONSTRUCT_OPTIONS = {"prune_threshold", "dtype", "include_images"}
PROGRESS_MIN_INTERVAL = 0.05  # seconds between progress frames of the same stage


@dataclass
class _Job:
    request_id: Any
    kind: str
    cancel: threading.Event = field(default_factory=threading.Event)
    thread: threading.Thread | None = None


class WorkerServer:
    """Serves one client over a pair of binary streams (normally the process's stdin/stdout)."""

    def __init__(
        self,
        reader: BinaryIO,
        writer: BinaryIO,
        checkpoint: str | None = None,
        device: str = "auto",
        preset: str | None = None,
        heartbeat_interval: float = 1.0,
        log: Callable[[str], None] | None = None,
        dtype: str = "auto",
    ):
        self._reader = reader
        self._writer = writer
        self.checkpoint = checkpoint
        self.device = device
        self.preset = preset
        self.dtype = dtype  # load_model's: every request runs in the precision the model was loaded in
        self.heartbeat_interval = heartbeat_interval
        self._log = log or (lambda text: print(f"yonosplat worker: {text}", file=sys.stderr, flush=True))
        self._write_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._model_lock = threading.Lock()
        self._job: _Job | None = None
        self._model = None
        self._stopping = threading.Event()
        self._client_gone = False

    # ------------------------------------------------------------------ main loop

    def serve(self) -> int:
        """Serve until shutdown or end of input. Returns the exit code (3 after a protocol error)."""
        self._send(
            Message(
                protocol.HELLO,
                {
                    "protocol_version": protocol.PROTOCOL_VERSION,
                    "yonosplat_version": __version__,
                    "python_version": platform.python_version(),
                    "host": socket.gethostname(),
                    "pid": os.getpid(),
                },
            )
        )
        heartbeat = threading.Thread(target=self._heartbeat_loop, name="yonosplat-heartbeat", daemon=True)
        heartbeat.start()
        try:
            return self._loop()
        finally:
            self._stopping.set()
            job = self._job
            if job is not None:
                job.cancel.set()
            # A daemon thread still writing a frame when the interpreter exits makes Python abort
            # (SIGABRT): let the heartbeat see the stop first; a blocked write is waited for briefly.
            heartbeat.join(self.heartbeat_interval + 1.0)

    def wait_until_idle(self, timeout: float) -> bool:
        """Wait for the running job (if any) to end; False if it still runs after ``timeout`` s."""
        job = self._job
        if job is not None and job.thread is not None:
            job.thread.join(timeout)
            return not job.thread.is_alive()
        return True

    def _loop(self) -> int:
        while True:
            try:
                message = protocol.read_message(self._reader)
            except ProtocolVersionError as exc:
                refusal = ProtocolVersionError(exc.theirs, exc.ours, who="the client")
                self._log(f"stopping: {refusal}")
                self._send_error(None, refusal, fatal=True)
                return 3
            except MalformedMessage as exc:  # the whole frame was read: answer it and go on
                self._log(f"refused a frame: {exc}")
                self._send_error(exc.request_id, exc)
                continue
            except ProtocolError as exc:  # the stream is out of step: nothing after this can be read
                self._log(f"stopping: {exc}")
                self._send_error(exc.request_id, exc, fatal=True)
                return 3
            except OSError as exc:  # our input broke under us: the client is gone
                self._log(f"stopping: cannot read requests ({exc})")
                return 0
            if message is None:  # the client closed our input: answer what it asked last, then stop
                self._finish_last_job()
                return 0
            if message.type == protocol.SHUTDOWN:
                self._send(Message(protocol.BYE, {"id": message.get("id")}))
                return 0
            if message.type == protocol.CANCEL:
                job = self._job
                if job is not None and job.request_id == message.get("id"):
                    self._log("cancel requested")
                    job.cancel.set()
                continue
            handler = {protocol.HANDSHAKE: self._handshake, protocol.RECONSTRUCT: self._reconstruct}.get(message.type)
            if handler is None:
                known = ", ".join((protocol.HANDSHAKE, protocol.RECONSTRUCT, protocol.CANCEL, protocol.SHUTDOWN))
                self._send_error(message.get("id"), MalformedMessage(
                    f"unknown request type {message.type!r}; a worker answers {known}"))
                continue
            self._start(message, handler)

    def _finish_last_job(self) -> None:
        """A request sent just before the client closed our input still gets its reply, unless
        the client stops reading too (a heartbeat or reply then fails): then the job is cancelled."""
        job = self._job
        if job is None or job.thread is None:
            return
        while job.thread.is_alive():
            if self._client_gone:
                job.cancel.set()
                return
            job.thread.join(0.1)

    def _start(self, message: Message, handler: Callable[[Message, _Job], Message]) -> None:
        with self._state_lock:
            if self._job is not None:
                busy = InputError(f"the worker is busy with request {self._job.request_id}; send one request at a time")
                self._send_error(message.get("id"), busy)
                return
            job = self._job = _Job(message.get("id"), message.type)
        job.thread = threading.Thread(target=self._run, args=(job, handler, message), name="yonosplat-job", daemon=True)
        job.thread.start()

    def _run(self, job: _Job, handler: Callable[[Message, _Job], Message], message: Message) -> None:
        started = time.perf_counter()
        reply: Message | None = None
        error: BaseException | None = None
        try:
            reply = handler(message, job)
        except BaseException as exc:  # reported to the client, never raised out of the thread
            error = exc
        # Free the slot before replying: the client may send its next request at once.
        with self._state_lock:
            self._job = None
        if error is not None:
            self._log(f"{job.kind} {job.request_id}: {type(error).__name__}: {error}")
            if not isinstance(error, YoNoSplatError):  # a bug: its traceback goes to the log too
                self._log("".join(traceback.format_exception(error)).rstrip())
            self._send_error(job.request_id, error)
        else:
            self._log(f"{job.kind} {job.request_id}: done in {time.perf_counter() - started:.2f} s")
            try:
                self._send(reply)
            except Exception as exc:  # the reply could not be encoded (nothing was written yet)
                self._send_error(job.request_id, exc)

    def _heartbeat_loop(self) -> None:
        while not self._stopping.wait(self.heartbeat_interval):
            job = self._job
            if job is not None:
                self._send(Message(protocol.HEARTBEAT, {"id": job.request_id}))

    # ------------------------------------------------------------------ sending

    def _send(self, message: Message) -> None:
        if self._client_gone:
            return
        with self._write_lock:
            try:
                protocol.write_message(self._writer, message)
            except (OSError, ValueError):
                self._client_gone = True  # broken pipe; the main loop sees end of input next

    def _send_error(self, request_id: Any, exc: BaseException, fatal: bool = False) -> None:
        """An error reply. A YoNoSplatError is the user's to fix: its message is the whole story.
        Anything else is a bug in the worker: "user_error" is false and the traceback comes along."""
        user_error = isinstance(exc, YoNoSplatError)
        fields = {
            "id": request_id,
            "error_type": _error_type(exc),
            "message": str(exc),
            "user_error": user_error,
            "traceback": None if user_error else "".join(traceback.format_exception(exc)),
            "fatal": fatal,
        }
        if isinstance(exc, ProtocolVersionError):
            fields.update(worker_protocol_version=exc.ours, client_protocol_version=exc.theirs)
        self._send(Message(protocol.ERROR, fields))

    def _progress(self, job: _Job) -> Callable[[str, float], None]:
        """A progress callback that forwards to the client, at most every PROGRESS_MIN_INTERVAL per stage."""
        last = {"stage": None, "time": 0.0}

        def report(stage: str, fraction: float) -> None:
            now = time.monotonic()
            fraction = float(fraction)
            if stage == last["stage"] and fraction < 1.0 and now - last["time"] < PROGRESS_MIN_INTERVAL:
                return
            if stage != last["stage"]:
                self._log(f"{stage}")
            last.update(stage=stage, time=now)
            self._send(Message(protocol.PROGRESS, {"id": job.request_id, "stage": stage, "fraction": fraction}))

        return report

    # ------------------------------------------------------------------ requests

    def _handshake(self, message: Message, job: _Job) -> Message:
        theirs = message.get("protocol_version")
        if theirs != protocol.PROTOCOL_VERSION:
            raise ProtocolVersionError(theirs, protocol.PROTOCOL_VERSION, who="the client")
        model = self._ensure_model(self._progress(job))
        return Message(protocol.INFO, {"id": job.request_id, **self._describe(model)})

    def _ensure_model(self, progress: Callable[[str, float], None]):
        with self._model_lock:
            if self._model is None:
                progress("loading model", 0.0)
                import yonosplat  # torch is imported here, after the hello went out

                self._model = yonosplat.load_model(checkpoint=self.checkpoint, device=self.device, preset=self.preset,
                                                   dtype=self.dtype)
                progress("loading model", 1.0)
            return self._model

    def _describe(self, model) -> dict[str, Any]:
        import torch

        parameter = next(iter(model.parameters()), None)
        device = parameter.device if parameter is not None else torch.device("cpu")
        config = getattr(model, "cfg", None)
        model_info = getattr(model, "info", None) or {}
        info = {
            "protocol_version": protocol.PROTOCOL_VERSION,
            "yonosplat_version": __version__,
            "torch_version": torch.__version__,
            "device": str(device),
            "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor(),
            "model": model_info.get("name") or getattr(config, "name", type(model).__name__),
            "model_trained": bool(model_info.get("trained", False)),
            "architecture": getattr(config, "name", None),
            "checkpoint": self.checkpoint,
            "parameters": int(model_info.get("parameters") or sum(p.numel() for p in model.parameters())),
            "dtype": model_info.get("dtype"),
            "dtype_reason": model_info.get("dtype_reason"),
        }
        return info

    def _reconstruct(self, message: Message, job: _Job) -> Message:
        names = message.get("names")
        if not isinstance(names, list) or len(names) != len(message.blobs) or not all(
                isinstance(name, str) for name in names):
            raise InputError(
                f"reconstruct request carries {len(message.blobs)} images but names {str(names)[:200]}; "
                "send one name (a string) per image"
            )
        options = message.get("options") or {}
        if not isinstance(options, dict):
            raise InputError(f"reconstruct options must be an object of name: value, got {str(options)[:200]}")
        unknown = sorted(set(options) - RECONSTRUCT_OPTIONS)
        if unknown:
            raise InputError(f"unknown reconstruct options {unknown}; known: {sorted(RECONSTRUCT_OPTIONS)}")
        passed = {key: options[key] for key in ("prune_threshold", "dtype") if key in options}
        if "prune_threshold" in passed:
            passed["prune_threshold"] = RANGES["prune_threshold"].check(
                passed["prune_threshold"], "reconstruct option prune_threshold")
        if "dtype" in passed and not isinstance(passed["dtype"], str):
            raise InputError(f"reconstruct option dtype {passed['dtype']!r}: give the name of a precision")
        include_images = options.get("include_images", True)
        if not isinstance(include_images, bool):
            raise InputError(f"reconstruct option include_images {include_images!r}: give true or false")
        progress = self._progress(job)
        model = self._ensure_model(progress)

        images = []
        for index, (name, data) in enumerate(zip(names, message.blobs)):
            if job.cancel.is_set():
                raise Cancelled("reconstruction cancelled while decoding images")
            progress("decoding images", index / len(names))
            # Decoded exactly as a file read in process (EXIF, gray, alpha, 16-bit): same arrays.
            images.append(load_image_bytes(data, str(name)))
        progress("decoding images", 1.0)

        import yonosplat

        recon = yonosplat.reconstruct(
            model,
            images,
            intrinsics=message.arrays.get("intrinsics"),
            c2w=message.arrays.get("c2w"),
            progress=progress,
            cancel=job.cancel,
            names=[str(name) for name in names],
            **passed,
        )
        recon.info["worker_host"] = socket.gethostname()
        if job.cancel.is_set():
            raise Cancelled("reconstruction cancelled")
        progress("sending result", 1.0)
        return protocol.reconstruction_to_message(recon, job.request_id, include_images=include_images)


def _error_type(exc: BaseException) -> str:
    """The class name an error travels under: a subclass of an error the client knows goes as
    that error, so the client raises the same kind (clients map these names back)."""
    for known in (ProtocolVersionError, InputError, CheckpointError, Cancelled):
        if isinstance(exc, known):
            return known.__name__
    return type(exc).__name__


def claim_stdio() -> tuple[BinaryIO, BinaryIO]:
    """Take stdin/stdout for the protocol; afterwards fd 1 and sys.stdout write to stderr and
    fd 0 reads the null device, so nothing else can touch the protocol streams."""
    sys.stdout.flush()
    protocol_out = os.fdopen(os.dup(1), "wb")
    protocol_in = os.fdopen(os.dup(0), "rb")
    os.dup2(2, 1)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    sys.stdout = sys.stderr
    return protocol_in, protocol_out


def serve_stdio(checkpoint: str | None = None, device: str = "auto", preset: str | None = None,
                dtype: str = "auto") -> int:
    """Run the worker on this process's stdin/stdout (what `yonosplat worker` does)."""
    protocol_in, protocol_out = claim_stdio()
    server = WorkerServer(protocol_in, protocol_out, checkpoint=checkpoint, device=device, preset=preset, dtype=dtype)
    code = server.serve()
    if not server.wait_until_idle(2.0):
        # A model call that ignores cancel: leave without waiting for it.
        sys.stderr.flush()
        os._exit(code)
    return code
