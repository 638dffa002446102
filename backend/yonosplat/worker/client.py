"""WorkerClient: use the backend through a separate `yonosplat worker` process.

Numpy only (no torch), so Blender's own Python can use it. The worker may run locally
(``[python, "-m", "yonosplat.cli", "worker"]``) or on a GPU host through any command
that connects stdin/stdout, such as ``["ssh", "gpu-box", "/opt/venv/bin/yonosplat", "worker"]``.

    with WorkerClient(argv) as client:             # starts the worker and handshakes
        print(client.info["device"])
        recon = client.reconstruct([("a.jpg", data_a), ("b.jpg", data_b)], progress=cb, cancel=event)

Faults become WorkerError subclasses that name the command: it fails to start, dies,
stays silent longer than ``timeout`` (the worker sends a heartbeat every second while
busy), or sends bytes that are not the protocol. The process is then killed, and the
next call starts a fresh one. Cancel: the client asks the worker to stop; if it has not
stopped within ``cancel_grace`` seconds (a model call that cannot be interrupted), the
client kills it, raises Cancelled at once, and the next call starts a fresh worker
(which reloads the model).
"""

from __future__ import annotations

import itertools
import os
import queue
import shlex
import signal
import subprocess
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from .. import __version__
from ..errors import Cancelled, CheckpointError, InputError
from ..reconstruction import Reconstruction
from . import protocol
from .protocol import Message, ProtocolError, ProtocolVersionError, WorkerError

__all__ = [
    "WorkerClient",
    "WorkerError",
    "WorkerStartError",
    "WorkerDied",
    "WorkerTimeout",
    "RemoteError",
    "ProtocolError",
    "ProtocolVersionError",
]

DEFAULT_TIMEOUT = 10.0  # seconds of silence while busy before the worker counts as hung
DEFAULT_START_TIMEOUT = 60.0  # seconds until the first frame (interpreter start, imports, ssh log-in)
DEFAULT_CANCEL_GRACE = 1.5  # seconds the worker gets to stop after a cancel before it is killed
STDERR_TAIL_LINES = 40

ProgressCallback = Callable[[str, float], None]


class WorkerStartError(WorkerError):
    """The worker command could not be started at all."""


class WorkerDied(WorkerError):
    """The worker process exited while the client waited for it."""


class WorkerTimeout(WorkerError):
    """The worker sent nothing (not even a heartbeat) for longer than the timeout."""


class RemoteError(WorkerError):
    """An unexpected exception inside the worker (a bug); ``remote_traceback`` holds its traceback."""


# Errors the worker reports that mean the same thing on this side.
_REMOTE_ERROR_TYPES = {"InputError": InputError, "CheckpointError": CheckpointError, "Cancelled": Cancelled}


class _Connection:
    """One running worker process, with reader, writer and stderr threads around its pipes."""

    def __init__(self, argv: list[str], env: dict | None, cwd: str | None, on_stderr: Callable[[str], None] | None):
        kwargs: dict[str, Any] = {}
        if os.name == "posix":
            kwargs["start_new_session"] = True  # own process group: killing it takes wrappers' children too
        elif hasattr(subprocess, "CREATE_NO_WINDOW"):
            kwargs["creationflags"] = subprocess.CREATE_NO_WINDOW  # no console window popping up from Blender
        self.proc = subprocess.Popen(
            argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=cwd, **kwargs
        )
        _enlarge_pipe(self.proc.stdout)
        self.inbox: queue.Queue = queue.Queue()
        self._outbox: queue.Queue = queue.Queue()
        self.stderr_tail: deque[str] = deque(maxlen=STDERR_TAIL_LINES)
        self._on_stderr = on_stderr
        self.last_activity = time.monotonic()
        self._threads = [
            threading.Thread(target=self._read_loop, name="yonosplat-worker-reader", daemon=True),
            threading.Thread(target=self._write_loop, name="yonosplat-worker-writer", daemon=True),
            threading.Thread(target=self._stderr_loop, name="yonosplat-worker-stderr", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def _touch(self) -> None:
        self.last_activity = time.monotonic()

    def _read_loop(self) -> None:
        try:
            while True:
                message = protocol.read_message(self.proc.stdout, on_progress=self._touch)
                self._touch()
                if message is None:
                    self.inbox.put(("eof", None))
                    return
                self.inbox.put(("message", message))
        except ProtocolError as exc:
            self.inbox.put(("garbage", exc))
        except (OSError, ValueError) as exc:  # pipe closed under us by kill()
            self.inbox.put(("eof", exc))

    def _write_loop(self) -> None:
        while True:
            message = self._outbox.get()
            try:
                if message is None:
                    self.proc.stdin.close()  # the worker sees end of input and exits
                    return
                protocol.write_message(self.proc.stdin, message, on_progress=self._touch)
            except (OSError, ValueError):
                return  # broken pipe: the worker is gone; the reader reports it

    def _stderr_loop(self) -> None:
        try:
            for raw in iter(self.proc.stderr.readline, b""):
                line = raw.decode("utf-8", "replace").rstrip("\r\n")
                self.stderr_tail.append(line)
                if self._on_stderr is not None:
                    try:
                        self._on_stderr(line)
                    except Exception:  # a logging callback must not break the connection
                        pass
        except (OSError, ValueError):
            pass

    def send(self, message: Message) -> None:
        self._outbox.put(message)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def tail(self, wait: float = 0.0) -> str:
        """The last lines the worker wrote to stderr (waiting up to ``wait`` s for them to arrive)."""
        if wait:
            self._threads[2].join(wait)
        return "\n".join(self.stderr_tail)

    def exit_code(self, wait: float) -> int | None:
        try:
            return self.proc.wait(wait)
        except subprocess.TimeoutExpired:
            return None

    def kill(self) -> None:
        if self.proc.poll() is None:
            try:
                if os.name == "posix":
                    os.killpg(self.proc.pid, signal.SIGKILL)
                else:
                    self.proc.kill()
            except OSError:
                try:
                    self.proc.kill()
                except OSError:
                    pass
        self.exit_code(5.0)
        self._outbox.put(None)
        for thread in self._threads:
            thread.join(1.0)
        # Close only pipes whose thread has finished: closing a buffered pipe that another
        # thread is blocked on would block here too.
        for pipe, thread in zip((self.proc.stdout, self.proc.stdin, self.proc.stderr), self._threads):
            if not thread.is_alive():
                try:
                    pipe.close()
                except (OSError, ValueError):
                    pass

    def shutdown(self, wait: float = 2.0) -> None:
        """Ask the worker to exit, then kill it if it has not within ``wait`` seconds."""
        if self.proc.poll() is None:
            self.send(Message(protocol.SHUTDOWN))
            self._outbox.put(None)
            self.exit_code(wait)
        self.kill()


class WorkerClient:
    """A `yonosplat worker` process reached through stdin/stdout. Thread-safe: one request at a time.

    argv: the worker command as a list (run without a shell), e.g. from ``shlex.split``.
    timeout: seconds without any message from a busy worker before it counts as hung.
    start_timeout: seconds to wait for the worker's first message after starting it.
    cancel_grace: seconds a cancelled worker gets to stop before it is killed.
    on_stderr: called with each line the worker writes to stderr (its log).
    progress: receives model-loading progress during the initial handshake.
    cancel: set it to abandon the initial handshake (raises Cancelled; the worker is stopped).
    """

    def __init__(
        self,
        argv: Sequence[str],
        timeout: float = DEFAULT_TIMEOUT,
        *,
        start_timeout: float = DEFAULT_START_TIMEOUT,
        cancel_grace: float = DEFAULT_CANCEL_GRACE,
        env: dict[str, str] | None = None,
        cwd: str | os.PathLike | None = None,
        on_stderr: Callable[[str], None] | None = None,
        progress: ProgressCallback | None = None,
        cancel: threading.Event | None = None,
    ):
        if isinstance(argv, (str, bytes)) or not argv or not all(isinstance(a, str) for a in argv):
            raise InputError(
                f"worker command must be a non-empty list of strings (split it with shlex.split), got {argv!r}"
            )
        for name, value in (("timeout", timeout), ("start_timeout", start_timeout), ("cancel_grace", cancel_grace)):
            if not value > 0:
                raise InputError(f"WorkerClient {name} must be a positive number of seconds, got {value!r}")
        self.argv = list(argv)
        self.timeout = float(timeout)
        self.start_timeout = float(start_timeout)
        self.cancel_grace = float(cancel_grace)
        self._env = env
        self._cwd = None if cwd is None else str(cwd)
        self._on_stderr = on_stderr
        self._lock = threading.RLock()
        self._conn: _Connection | None = None
        self._info: dict[str, Any] = {}
        self._ids = itertools.count(1)
        self.handshake(progress=progress, cancel=cancel)

    # ------------------------------------------------------------------ public API

    @property
    def command(self) -> str:
        """The worker command as one line, for messages."""
        return shlex.join(self.argv)

    @property
    def pid(self) -> int | None:
        """Process id of the running worker (of the wrapper, e.g. ssh, for remote workers)."""
        conn = self._conn
        return conn.proc.pid if conn is not None and conn.alive() else None

    @property
    def info(self) -> dict[str, Any]:
        """What the last handshake reported (versions, device, model)."""
        return dict(self._info)

    def stderr_tail(self) -> str:
        conn = self._conn
        return conn.tail() if conn is not None else ""

    def handshake(self, progress: ProgressCallback | None = None,
                  cancel: threading.Event | None = None) -> dict[str, Any]:
        """Start the worker if it is not running; return protocol and yonosplat versions,
        torch version, device and model (the worker loads its model during the first handshake).
        Setting ``cancel`` stops the wait (raises Cancelled) and ends a worker still starting."""
        with self._lock:
            self._ensure_started(progress, cancel)
            return dict(self._info)

    def reconstruct(
        self,
        images: Iterable[tuple[str, bytes] | str | os.PathLike],
        intrinsics: np.ndarray | None = None,
        c2w: np.ndarray | None = None,
        options: dict[str, Any] | None = None,
        progress: ProgressCallback | None = None,
        cancel: threading.Event | None = None,
    ) -> Reconstruction:
        """Reconstruct a scene in the worker.

        images: (name, encoded JPEG/PNG bytes) pairs, or paths whose bytes are sent.
        intrinsics: (V, 3, 3) pixel K of the images, or None to let the model predict them.
        c2w: (V, 4, 4) OpenCV camera-to-world, or None to let the model predict poses.
        options: prune_threshold and dtype (passed to yonosplat.reconstruct); include_images
            (default True) sends the network's input crops back as ``images``.
        Raises Cancelled when ``cancel`` is set, InputError for bad input, WorkerError on faults.
        """
        names, blobs = _encoded_images(images)
        arrays = {}
        if intrinsics is not None:
            arrays["intrinsics"] = _camera_array(intrinsics, "intrinsics", (3, 3), len(names))
        if c2w is not None:
            arrays["c2w"] = _camera_array(c2w, "c2w", (4, 4), len(names))
        if options is not None and not isinstance(options, dict):
            raise InputError(f"reconstruct options must be a dict, got {type(options).__name__}")
        with self._lock:
            if cancel is not None and cancel.is_set():
                raise Cancelled("reconstruction cancelled before it started")
            conn = self._ensure_started(progress, cancel)  # a (re)start is cancellable too
            request_id = next(self._ids)
            fields = {"id": request_id, "names": names, "options": dict(options or {})}
            conn.send(Message(protocol.RECONSTRUCT, fields, arrays, blobs))
            reply = self._wait_for(protocol.RESULT, request_id, "the reconstruction", self.timeout, progress, cancel)
            recon = protocol.message_to_reconstruction(reply)
            recon.info.setdefault("worker", self.command)
            return recon

    def close(self) -> None:
        """Ask the worker to exit (killed if it has not exited within ``shutdown``'s wait)."""
        conn, self._conn = self._conn, None
        if conn is not None:
            conn.shutdown()

    def __enter__(self) -> "WorkerClient":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # ------------------------------------------------------------------ internals

    def _ensure_started(self, progress: ProgressCallback | None, cancel: threading.Event | None = None) -> _Connection:
        if self._conn is not None and self._conn.alive():
            return self._conn
        self._discard()
        try:
            self._conn = _Connection(self.argv, self._env, self._cwd, self._on_stderr)
        except OSError as exc:
            raise WorkerStartError(
                f"cannot start the worker `{self.command}`: {exc.strerror or exc}. "
                "Check the worker command (the program must exist and be executable)"
            ) from None
        try:
            hello = self._wait_for(protocol.HELLO, None, "start-up", self.start_timeout, None, cancel)
            theirs = hello.get("protocol_version")
            if theirs != protocol.PROTOCOL_VERSION:
                raise ProtocolVersionError(theirs, protocol.PROTOCOL_VERSION, who=f"the worker `{self.command}`")
            request_id = next(self._ids)
            self._conn.send(
                Message(
                    protocol.HANDSHAKE,
                    {"id": request_id, "protocol_version": protocol.PROTOCOL_VERSION, "client_version": __version__},
                )
            )
            # The worker loads its model here: heartbeats keep the watchdog quiet meanwhile.
            info = self._wait_for(protocol.INFO, request_id, "the handshake", self.timeout, progress, cancel)
        except BaseException:
            self._discard()
            raise
        self._info = {**hello.fields, **info.fields}
        self._info.pop("id", None)
        return self._conn

    def _discard(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            conn.kill()

    def _wait_for(
        self,
        expected: str,
        request_id: int | None,
        phase: str,
        timeout: float,
        progress: ProgressCallback | None,
        cancel: threading.Event | None,
    ) -> Message:
        """Wait for the ``expected`` reply, forwarding progress and watching for faults and cancel."""
        conn = self._conn
        cancel_deadline = None
        while True:
            if cancel is not None and cancel_deadline is None and cancel.is_set():
                conn.send(Message(protocol.CANCEL, {"id": request_id}))
                cancel_deadline = time.monotonic() + self.cancel_grace
            try:
                kind, item = conn.inbox.get(timeout=0.05)
            except queue.Empty:
                now = time.monotonic()
                if cancel_deadline is not None and now > cancel_deadline:
                    self._discard()
                    raise Cancelled(
                        f"cancelled; the worker did not stop within {self.cancel_grace:g} s, so it was stopped "
                        "(the next run starts a fresh worker)"
                    ) from None
                if now - conn.last_activity > timeout:
                    tail = conn.tail()
                    self._discard()
                    raise WorkerTimeout(
                        f"the worker `{self.command}` sent nothing for {timeout:g} s during {phase}: it seems "
                        f"to hang, so it was stopped; the next run starts a fresh worker.{_format_tail(tail)}"
                    ) from None
                continue
            if kind == "eof":
                code = conn.exit_code(2.0)
                tail = conn.tail(wait=1.0)
                self._discard()
                how = "closed its output" if code is None else f"exited with code {code}"
                raise WorkerDied(
                    f"the worker `{self.command}` {how} during {phase}; the next run starts a fresh worker."
                    f"{_format_tail(tail)}"
                )
            if kind == "garbage":
                tail = conn.tail(wait=0.2)
                self._discard()
                if isinstance(item, ProtocolVersionError):
                    raise ProtocolVersionError(item.theirs, item.ours, who=f"the worker `{self.command}`") from None
                raise ProtocolError(
                    f"the worker `{self.command}` sent something that is not the worker protocol during {phase}: "
                    f"{item}. Anything else writing to its stdout (e.g. shell start-up files echoing text over "
                    f"ssh) corrupts the protocol.{_format_tail(tail)}"
                ) from None
            message: Message = item
            if message.type == protocol.HEARTBEAT:
                continue
            fatal = message.type == protocol.ERROR and message.get("fatal")
            if request_id is not None and message.get("id") != request_id and not fatal:
                continue  # a late reply to an earlier request that was abandoned (cancelled)
            if message.type == protocol.PROGRESS:
                if progress is not None:
                    try:
                        progress(str(message.get("stage", "")), float(message.get("fraction", 0.0)))
                    except BaseException:
                        self._discard()  # the request is abandoned; do not leave the worker busy
                        raise
                continue
            if message.type == protocol.ERROR:
                if message.get("fatal"):
                    self._discard()
                raise self._remote_error(message)
            if message.type == expected:
                if cancel is not None and cancel.is_set():
                    raise Cancelled(f"cancelled during {phase} (its answer came in just after the cancel)")
                return message
            self._discard()
            raise ProtocolError(
                f"the worker `{self.command}` sent an unexpected {message.type!r} message during {phase} "
                f"(expected {expected!r})"
            )

    def _remote_error(self, message: Message) -> Exception:
        error_type = str(message.get("error_type", "Exception"))
        text = str(message.get("message", ""))
        local_type = _REMOTE_ERROR_TYPES.get(error_type)
        if error_type == "ProtocolVersionError":
            exc: Exception = ProtocolVersionError(
                message.get("worker_protocol_version"), protocol.PROTOCOL_VERSION, who=f"the worker `{self.command}`"
            )
        elif local_type is not None:
            exc = local_type(text)
        elif message.get("user_error") is False:  # older workers do not say; their errors read as before
            exc = RemoteError(f"internal error in the worker `{self.command}` (a bug, please report it): "
                              f"{error_type}: {text}")
        else:
            exc = RemoteError(f"the worker `{self.command}` failed: {error_type}: {text}")
        exc.remote_traceback = message.get("traceback")  # type: ignore[attr-defined]
        return exc


def _enlarge_pipe(pipe) -> None:
    """Ask Linux for a 1 MiB pipe buffer (default 64 KiB): large results then move in far
    fewer context switches. Best effort: other systems and limits keep the default."""
    try:
        import fcntl

        fcntl.fcntl(pipe.fileno(), fcntl.F_SETPIPE_SZ, 1 << 20)
    except (ImportError, AttributeError, OSError):
        pass


def _format_tail(tail: str) -> str:
    if not tail.strip():
        return " (it wrote nothing to stderr)"
    return "\nLast lines of its stderr:\n" + tail[-4000:]


def _encoded_images(images: Iterable) -> tuple[list[str], list[bytes]]:
    if isinstance(images, (str, bytes, os.PathLike)):
        raise InputError("images must be a list of (name, bytes) pairs or paths, not a single item")
    names, blobs = [], []
    for index, item in enumerate(images):
        if isinstance(item, (str, os.PathLike)):
            path = Path(item)
            try:
                data = path.read_bytes()
            except OSError as exc:
                raise InputError(f"cannot read image {path}: {exc.strerror or exc}") from None
            name = str(path)
        else:
            try:
                name, data = item
            except (TypeError, ValueError):
                raise InputError(f"image {index} must be a (name, encoded bytes) pair or a path, got {item!r:.80}")
            if not isinstance(data, (bytes, bytearray, memoryview)):
                raise InputError(f"image {name!r}: expected encoded JPEG/PNG bytes, got {type(data).__name__}")
            name = str(name)
        if len(data) == 0:
            raise InputError(f"image {name!r} is empty (0 bytes)")
        names.append(name)
        blobs.append(bytes(data))
    if not names:
        raise InputError("no images given: pass at least one (name, encoded bytes) pair")
    return names, blobs


def _camera_array(value: Any, name: str, matrix_shape: tuple[int, int], views: int) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.shape != (views, *matrix_shape):
        raise InputError(
            f"{name} must have shape ({views}, {matrix_shape[0]}, {matrix_shape[1]}) for {views} images, "
            f"got {array.shape}"
        )
    if not np.isfinite(array).all():
        raise InputError(f"{name} contains NaN or infinite values")
    return array
