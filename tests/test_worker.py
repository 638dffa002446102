"""The worker: protocol framing, and WorkerClient against real `yonosplat worker` processes.

Faults are staged with real subprocesses: the real worker killed mid-run, and small
scripts written to tmp_path standing in for broken workers (one that hangs, one that
writes garbage, one of another protocol version, a fake `ssh` that execs its command).
"""

from __future__ import annotations

import io
import os
import struct
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from yonosplat.errors import Cancelled, InputError, YoNoSplatError
from yonosplat.core import Cameras, GaussianScene
from yonosplat.reconstruction import Reconstruction
from yonosplat.worker import protocol
from yonosplat.worker.client import (
    ProtocolError,
    ProtocolVersionError,
    WorkerClient,
    WorkerDied,
    WorkerError,
    WorkerStartError,
    WorkerTimeout,
)

WORKER = [sys.executable, "-m", "yonosplat.cli", "worker", "--preset", "tiny"]


# --------------------------------------------------------------------------- helpers


def _png_bytes(image: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG")
    return buffer.getvalue()


def _test_images(count: int, size: tuple[int, int] = (96, 72), seed: int = 0) -> list[np.ndarray]:
    """Smooth random colour fields with a moving bright square: real-looking, not constant."""
    rng = np.random.default_rng(seed)
    width, height = size
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    images = []
    for i in range(count):
        phase = rng.uniform(0, 2 * np.pi, 3)
        rgb = np.stack([0.5 + 0.4 * np.sin(x / 9.0 + y / 13.0 + p) for p in phase], axis=-1)
        x0 = 10 + 6 * i
        rgb[20:40, x0 : x0 + 20] = 0.95
        images.append((rgb * 255).astype(np.uint8))
    return images


def _encoded(images: list[np.ndarray]) -> list[tuple[str, bytes]]:
    return [(f"view{i}.png", _png_bytes(image)) for i, image in enumerate(images)]


def _script(tmp_path: Path, name: str, body: str) -> list[str]:
    """A Python script in tmp_path, as an argv that runs it."""
    path = tmp_path / name
    path.write_text(textwrap.dedent(body))
    return [sys.executable, str(path)]


# A fake worker that speaks the real protocol for its hello and handshake, then misbehaves.
_FAKE_PREAMBLE = """
import sys, time
from yonosplat.worker import protocol as p
out, inp = sys.stdout.buffer, sys.stdin.buffer

def send(kind, **fields):
    p.write_message(out, p.Message(kind, fields))

def hello_and_handshake():
    send(p.HELLO, protocol_version=p.PROTOCOL_VERSION, yonosplat_version="fake", pid=0)
    request = p.read_message(inp)
    send(p.INFO, id=request.get("id"), device="cpu", torch_version="none", model="fake")
"""


@pytest.fixture(scope="module")
def tiny_model():
    """The same seeded tiny network the worker builds for --preset tiny, in this process."""
    import yonosplat

    return yonosplat.load_model(preset="tiny", device="cpu")


@pytest.fixture(scope="module")
def worker():
    """One real tiny-model worker shared by the tests that leave it usable."""
    client = WorkerClient(WORKER, timeout=20)
    yield client
    client.close()


# --------------------------------------------------------------------------- protocol


def test_frames_round_trip_arrays_blobs_and_byte_order():
    big_endian = np.arange(12, dtype=">f4").reshape(3, 4)
    message = protocol.Message(
        "anything",
        {"id": 7, "scalar": np.float32(1.5), "text": "héllo"},
        {"big": big_endian, "empty": np.zeros((0, 3), np.int32), "flags": np.array([True, False])},
        [b"\x89PNG fake bytes", b"x" * 3_000_000],
    )
    stream = io.BytesIO()
    protocol.write_message(stream, message)
    raw = stream.getvalue()
    assert raw[:4] == protocol.MAGIC
    assert struct.unpack_from("<H", raw, 4)[0] == protocol.PROTOCOL_VERSION
    stream.seek(0)
    decoded = protocol.read_message(stream)
    assert decoded.type == "anything"
    assert decoded.fields == {"id": 7, "scalar": 1.5, "text": "héllo"}
    assert decoded.arrays["big"].dtype == np.float32 and decoded.arrays["big"].dtype.isnative
    np.testing.assert_array_equal(decoded.arrays["big"], big_endian)
    assert decoded.arrays["empty"].shape == (0, 3)
    np.testing.assert_array_equal(decoded.arrays["flags"], [True, False])
    assert decoded.blobs == message.blobs
    assert protocol.read_message(stream) is None  # clean end of stream


def _frame(version: int = protocol.PROTOCOL_VERSION, header: bytes = b'{"type": "x"}', sizes=()) -> bytes:
    fixed = struct.pack("<4sHHII", protocol.MAGIC, version, 0, len(header), len(sizes))
    return fixed + header + b"".join(struct.pack("<Q", s) for s in sizes)


@pytest.mark.parametrize(
    "data, expected",
    [
        (b"Welcome to gpu-box! Last login: Mon", "not a worker frame"),
        (b"YNSW\x01", "inside a frame header"),
        (_frame(header=b"{not json"), "not valid JSON"),
        (_frame(header=b"[1, 2]"), "JSON object"),
        (_frame(sizes=(100,)) + b"short", "middle of payload 0"),
        (struct.pack("<4sHHII", protocol.MAGIC, 1, 0, 1 << 30, 0), "corrupt"),
        (_frame(header=b'{"type": "x", "arrays": {"a": {"dtype": "<f4", "shape": [5], "payload": 0}}}', sizes=(3,))
         + b"abc", "do not hold"),
    ],
)
def test_malformed_frames_raise_protocol_error(data, expected):
    with pytest.raises(ProtocolError, match=expected):
        protocol.read_message(io.BytesIO(data))


def test_other_protocol_version_names_both_versions():
    with pytest.raises(ProtocolVersionError) as caught:
        protocol.read_message(io.BytesIO(_frame(version=99)))
    assert "version 99" in str(caught.value) and f"version {protocol.PROTOCOL_VERSION}" in str(caught.value)


def _small_reconstruction(n: int = 50, views: int = 2) -> Reconstruction:
    rng = np.random.default_rng(1)
    scene = GaussianScene(
        means=rng.normal(size=(n, 3)).astype(np.float32),
        scales=rng.uniform(0.01, 0.1, (n, 3)).astype(np.float32),
        rotations=np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
        opacities=rng.uniform(size=n).astype(np.float32),
        sh=rng.normal(size=(n, 4, 3)).astype(np.float32),
    )
    cameras = Cameras(np.tile(np.eye(4, dtype=np.float32), (views, 1, 1)),
                      np.tile(np.float32([[100, 0, 48], [0, 100, 36], [0, 0, 1]]), (views, 1, 1)),
                      np.tile(np.int32([96, 72]), (views, 1)), ["a.png", "b.png"])
    return Reconstruction(
        scene=scene,
        cameras=cameras,
        view_index=np.repeat(np.arange(views, dtype=np.int32), n // views),
        predicted_focal=np.full((views, 2), 100, np.float32),
        model_intrinsics=np.tile(np.eye(3, dtype=np.float32), (views, 1, 1)),
        model_size=(224, 224),
        images=rng.integers(0, 255, (views, 8, 8, 3), dtype=np.uint8),
        poses_given=True,
        info={"model": "tiny", "timings": {"network": np.float64(0.25)}},
    )


def _field(recon: Reconstruction, name: str):
    """A Reconstruction's array by name: the scene's Gaussians or its own fields."""
    return getattr(recon.scene if hasattr(recon.scene, name) else recon, name)


def test_reconstruction_survives_the_protocol():
    original = _small_reconstruction()
    stream = io.BytesIO()
    protocol.write_message(stream, protocol.reconstruction_to_message(original, request_id=4))
    stream.seek(0)
    copy = protocol.message_to_reconstruction(protocol.read_message(stream))
    for name in ("means", "covariances", "scales", "rotations", "opacities", "sh", "view_index", "c2w",
                 "intrinsics", "image_sizes", "predicted_focal", "model_intrinsics", "images"):
        np.testing.assert_array_equal(_field(copy, name), _field(original, name), err_msg=name)
        assert _field(copy, name).dtype == _field(original, name).dtype, name
    assert copy.model_size == (224, 224) and copy.sources == ["a.png", "b.png"] and copy.poses_given
    assert copy.scene.sh_degree == 1 and copy.info["timings"]["network"] == 0.25


def test_client_module_imports_without_torch_pillow_or_opencv():
    # What a bare Blender Python has: numpy only.
    code = (
        "import sys, yonosplat.worker.client\n"
        "heavy = [m for m in ('torch', 'PIL', 'cv2') if m in sys.modules]\n"
        "assert not heavy, f'imported {heavy}'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# --------------------------------------------------------------------------- a real worker


def test_handshake_reports_versions_device_and_model(worker):
    from importlib.metadata import version

    info = worker.handshake()
    assert info["protocol_version"] == protocol.PROTOCOL_VERSION
    assert info["torch_version"] == version("torch")  # the same venv; this process need not import torch
    assert info["device"] == "cpu"
    assert info["model"].startswith("tiny") and info["architecture"] == "tiny"
    assert info["parameters"] > 0


def test_same_reconstruction_as_in_process(worker, tiny_model):
    import yonosplat

    images = _test_images(2)
    expected = yonosplat.reconstruct(tiny_model, images)
    stages = []
    got = worker.reconstruct(_encoded(images), progress=lambda stage, fraction: stages.append(stage))
    assert got.num_gaussians == expected.num_gaussians > 0
    for name in ("means", "covariances", "scales", "rotations", "opacities", "sh", "c2w", "predicted_focal"):
        np.testing.assert_allclose(_field(got, name), _field(expected, name), rtol=1e-4, atol=1e-5, err_msg=name)
    np.testing.assert_array_equal(got.view_index, expected.view_index)
    np.testing.assert_array_equal(got.images, expected.images)
    assert got.sources == ["view0.png", "view1.png"]
    assert "decoding images" in stages and len(stages) >= 3


def test_given_cameras_travel_to_the_worker(worker):
    K = np.tile(np.float64([[80.0, 0, 48], [0, 80.0, 36], [0, 0, 1]]), (2, 1, 1))
    c2w = np.tile(np.eye(4), (2, 1, 1))
    c2w[1, :3, 3] = [0.5, 0.0, 0.1]
    got = worker.reconstruct(_encoded(_test_images(2, seed=3)), intrinsics=K, c2w=c2w,
                             options={"include_images": False, "prune_threshold": 0.0})
    assert got.poses_given and got.intrinsics_given and got.images is None
    np.testing.assert_allclose(got.c2w, c2w, atol=1e-6)  # posed mode: results in the caller's frame
    np.testing.assert_allclose(got.intrinsics, K, atol=1e-4)
    assert got.num_gaussians == 2 * got.model_size[0] * got.model_size[1]  # nothing pruned at threshold 0


def test_bad_input_is_an_input_error_and_the_worker_survives(worker):
    pid = worker.pid
    images = _encoded(_test_images(2))
    with pytest.raises(InputError, match="broken.jpg"):
        worker.reconstruct([images[0], ("broken.jpg", b"\xff\xd8 not really a jpeg")])
    with pytest.raises(InputError, match="unknown reconstruct options"):
        worker.reconstruct(images, options={"prune_treshold": 0.1})
    with pytest.raises(InputError, match=r"c2w must have shape \(2, 4, 4\)"):
        worker.reconstruct(images, c2w=np.eye(4))
    with pytest.raises(InputError, match="no images"):
        worker.reconstruct([])
    assert worker.pid == pid
    assert worker.reconstruct(images[:1]).num_views == 1


def _cancel_on_first_progress(cancel: threading.Event, marks: dict):
    def progress(stage, fraction):
        if not cancel.is_set():
            marks["set"] = time.monotonic()
            cancel.set()

    return progress


def test_cancel_returns_within_two_seconds(worker):
    # However busy the machine: the worker stops by itself or is killed after cancel_grace.
    cancel, marks = threading.Event(), {}
    with pytest.raises(Cancelled):
        worker.reconstruct(_encoded(_test_images(2)), progress=_cancel_on_first_progress(cancel, marks), cancel=cancel)
    assert time.monotonic() - marks["set"] < 2.0


def test_cancel_is_honoured_by_the_worker_which_stays_usable(worker):
    worker.handshake()
    pid, grace = worker.pid, worker.cancel_grace
    worker.cancel_grace = 60.0  # wait for the worker's own answer, however slow this machine is
    try:
        cancel, marks = threading.Event(), {}
        with pytest.raises(Cancelled):
            worker.reconstruct(
                _encoded(_test_images(2)), progress=_cancel_on_first_progress(cancel, marks), cancel=cancel
            )
    finally:
        worker.cancel_grace = grace
    assert worker.pid == pid  # no kill was needed
    deadline = time.monotonic() + 5
    while "Cancelled: reconstruction cancelled" not in worker.stderr_tail() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert "cancel requested" in worker.stderr_tail()
    assert "Cancelled: reconstruction cancelled" in worker.stderr_tail()
    assert worker.reconstruct(_encoded(_test_images(1))).num_views == 1


def test_worker_killed_mid_run_gives_a_clear_error_and_the_next_run_restarts(worker):
    worker.handshake()  # (re)start it if an earlier test left it stopped
    victim = worker.pid

    def kill_on_first_progress(stage, fraction):
        if worker.pid == victim:
            os.kill(victim, 9)

    started = time.monotonic()
    with pytest.raises(WorkerDied) as caught:
        worker.reconstruct(_encoded(_test_images(6)), progress=kill_on_first_progress)
    assert time.monotonic() - started < 10
    assert "exited with code -9" in str(caught.value) and "yonosplat.cli worker" in str(caught.value)
    assert worker.reconstruct(_encoded(_test_images(1))).num_views == 1
    assert worker.pid not in (None, victim)


# --------------------------------------------------------------------------- faults


def test_missing_program_is_a_start_error_naming_it():
    with pytest.raises(WorkerStartError, match="no-such-yonosplat-binary") as caught:
        WorkerClient(["/nonexistent/no-such-yonosplat-binary", "worker"])
    assert isinstance(caught.value, WorkerError) and isinstance(caught.value, YoNoSplatError)


def test_worker_that_exits_at_once_reports_its_stderr():
    started = time.monotonic()
    with pytest.raises(WorkerDied) as caught:
        WorkerClient([sys.executable, "-m", "yonosplat.cli", "worker", "--no-such-flag"])
    assert time.monotonic() - started < 30
    message = str(caught.value)
    assert "exited with code 2" in message and "--no-such-flag" in message and "start-up" in message


def test_hanging_worker_times_out_within_seconds(tmp_path):
    argv = _script(tmp_path, "hangs.py", _FAKE_PREAMBLE + "hello_and_handshake()\ntime.sleep(600)\n")
    client = WorkerClient(argv, timeout=1.5)
    pid = client.pid
    started = time.monotonic()
    with pytest.raises(WorkerTimeout, match="sent nothing for 1.5 s") as caught:
        client.reconstruct(_encoded(_test_images(1)))
    assert time.monotonic() - started < 5
    assert "hangs.py" in str(caught.value)
    with pytest.raises(ProcessLookupError):  # the hung process was killed
        for _ in range(50):
            os.kill(pid, 0)
            time.sleep(0.1)
    client.close()


def test_cancel_kills_a_worker_that_does_not_stop(tmp_path):
    argv = _script(tmp_path, "deaf.py", _FAKE_PREAMBLE + """
hello_and_handshake()
request = p.read_message(inp)
while True:  # busy, heartbeating, ignoring cancel
    send(p.HEARTBEAT, id=request.get("id"))
    time.sleep(0.5)
""")
    client = WorkerClient(argv, timeout=30, cancel_grace=1.0)
    cancel = threading.Event()
    threading.Timer(0.5, cancel.set).start()
    started = time.monotonic()
    with pytest.raises(Cancelled, match="did not stop"):
        client.reconstruct(_encoded(_test_images(1)), cancel=cancel)
    assert time.monotonic() - started - 0.5 < 2.0
    assert client.pid is None
    client.close()


def test_worker_dying_mid_run_reports_its_stderr_and_a_hanging_restart_can_be_cancelled(tmp_path):
    marker = tmp_path / "started-once"
    argv = _script(tmp_path, "flaky.py", _FAKE_PREAMBLE + f"""
import os, pathlib
if pathlib.Path({str(marker)!r}).exists():
    time.sleep(600)  # the second start hangs before its hello
pathlib.Path({str(marker)!r}).touch()
hello_and_handshake()
p.read_message(inp)
sys.stderr.write("RuntimeError: CUDA out of memory\\n")
sys.stderr.flush()
os._exit(3)
""")
    client = WorkerClient(argv, timeout=30)
    with pytest.raises(WorkerDied, match="exited with code 3 during the reconstruction") as caught:
        client.reconstruct(_encoded(_test_images(1)))
    assert "CUDA out of memory" in str(caught.value) and "flaky.py" in str(caught.value)
    cancel = threading.Event()
    threading.Timer(0.3, cancel.set).start()
    started = time.monotonic()
    with pytest.raises(Cancelled):
        client.reconstruct(_encoded(_test_images(1)), cancel=cancel)  # restarts the worker, which hangs
    assert time.monotonic() - started < 0.3 + 2.0
    assert client.pid is None
    client.close()


def test_garbage_on_stdout_is_a_protocol_error_naming_the_command(tmp_path):
    argv = _script(tmp_path, "chatty.py", "print('Welcome to gpu-box, have a nice day', flush=True)\nimport time; time.sleep(60)\n")
    started = time.monotonic()
    with pytest.raises(ProtocolError, match="not the worker protocol") as caught:
        WorkerClient(argv)
    assert time.monotonic() - started < 10
    assert "chatty.py" in str(caught.value) and "Welcome to gpu" in str(caught.value)


def test_garbage_mid_run_is_a_protocol_error(tmp_path):
    argv = _script(tmp_path, "corrupt.py", _FAKE_PREAMBLE + """
hello_and_handshake()
p.read_message(inp)
out.write(p.MAGIC + bytes([1, 0, 0, 0, 9, 0, 0, 0, 0, 0, 0, 0]) + b"{not json")
out.flush()
time.sleep(60)
""")
    client = WorkerClient(argv, timeout=30)
    with pytest.raises(ProtocolError, match="not valid JSON"):
        client.reconstruct(_encoded(_test_images(1)))
    assert client.pid is None
    client.close()


def test_worker_of_another_protocol_version_names_both(tmp_path):
    argv = _script(tmp_path, "future.py", """
import struct, sys, time
header = b'{"type": "hello", "protocol_version": 99}'
sys.stdout.buffer.write(struct.pack("<4sHHII", b"YNSW", 99, 0, len(header), 0) + header)
sys.stdout.buffer.flush()
time.sleep(60)
""")
    with pytest.raises(ProtocolVersionError) as caught:
        WorkerClient(argv)
    message = str(caught.value)
    assert "version 99" in message and f"version {protocol.PROTOCOL_VERSION}" in message and "future.py" in message


def test_real_worker_refuses_a_client_of_another_version():
    process = subprocess.Popen(WORKER, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        hello = protocol.read_message(process.stdout)
        assert hello.type == protocol.HELLO and hello.get("protocol_version") == protocol.PROTOCOL_VERSION
        process.stdin.write(_frame(version=42, header=b'{"type": "handshake", "id": 1}'))
        process.stdin.flush()
        reply = protocol.read_message(process.stdout)
        assert reply.type == protocol.ERROR and reply.get("fatal")
        assert "version 42" in reply.get("message") and f"version {protocol.PROTOCOL_VERSION}" in reply.get("message")
        assert process.wait(timeout=30) == 3
    finally:
        process.kill()
        process.wait()


def test_worker_sends_heartbeats_while_busy(tiny_model):
    # The server in this process on a pair of pipes; the handshake's model load is the busy job.
    from yonosplat.worker.server import WorkerServer

    to_server_r, to_server_w = os.pipe()
    to_client_r, to_client_w = os.pipe()
    server = WorkerServer(os.fdopen(to_server_r, "rb"), os.fdopen(to_client_w, "wb"), preset="tiny", device="cpu",
                          heartbeat_interval=0.01, log=lambda text: None)
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    to_server, from_server = os.fdopen(to_server_w, "wb"), os.fdopen(to_client_r, "rb")
    assert protocol.read_message(from_server).type == protocol.HELLO
    protocol.write_message(to_server, protocol.Message(protocol.HANDSHAKE, {"id": 5, "protocol_version": 1}))
    replies = []
    while not replies or replies[-1].type not in (protocol.INFO, protocol.ERROR):
        replies.append(protocol.read_message(from_server))
    assert replies[-1].type == protocol.INFO
    heartbeats = [m for m in replies if m.type == protocol.HEARTBEAT]
    assert heartbeats and all(m.get("id") == 5 for m in heartbeats)
    protocol.write_message(to_server, protocol.Message(protocol.SHUTDOWN, {"id": 6}))
    assert protocol.read_message(from_server).type == protocol.BYE
    thread.join(10)
    assert not thread.is_alive()
    to_server.close()
    from_server.close()


def test_real_worker_exits_when_its_client_disappears():
    # Blender crashing (or an ssh link dropping) closes the worker's stdin: it must not linger.
    process = subprocess.Popen(WORKER, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert protocol.read_message(process.stdout).type == protocol.HELLO
        process.stdin.close()
        assert process.wait(timeout=30) == 0
    finally:
        process.kill()
        process.wait()


def test_through_a_wrapper_command_like_ssh(tmp_path):
    # Stands in for `ssh gpu-box CMD...`: drops the host name and execs the remote command.
    fake_ssh = _script(tmp_path, "fake_ssh.py", "import os, sys\nos.execvp(sys.argv[2], sys.argv[2:])\n")
    remote = [sys.executable, "-m", "yonosplat.worker", "--preset", "tiny"]  # the entry without the CLI
    with WorkerClient(fake_ssh + ["gpu-box"] + remote, timeout=20) as client:
        assert client.info["architecture"] == "tiny"
        recon = client.reconstruct(_encoded(_test_images(1)))
        assert recon.num_views == 1 and recon.num_gaussians > 0
        pid = client.pid
    with pytest.raises(ProcessLookupError):  # close() ended the worker
        for _ in range(50):
            os.kill(pid, 0)
            time.sleep(0.1)


def test_stray_prints_in_the_worker_go_to_stderr(tmp_path):
    argv = _script(tmp_path, "noisy.py", """
import os, sys
from yonosplat.worker import server
reader, writer = server.claim_stdio()
print("a stray print from some library")
os.write(1, b"a stray write to fd 1\\n")
sys.exit(server.WorkerServer(reader, writer, preset="tiny").serve())
""")
    lines = []
    with WorkerClient(argv, timeout=20, on_stderr=lines.append) as client:
        assert client.info["architecture"] == "tiny"  # the handshake frames arrived intact
    # After close() the stderr reader has finished: every line the worker wrote is here.
    assert "a stray print from some library" in lines and "a stray write to fd 1" in lines

