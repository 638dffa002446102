"""Hostile input, second round (issue 26): what a user out to break yonosplat would try.

One section per class of fault: the worker's frames, checkpoint configs, headers that lie,
writers and non-finite values, impossible cameras, output folders, option values and the
messages. Everything runs for real: worker processes fed raw bytes, the command line in
subprocesses, files written byte by byte, a tmpfs mount and chattr where the machine
allows them, and the add-on in Blender's Python. Each test checks the mechanism with
several cases, not one example.
"""

from __future__ import annotations

import gzip
import json
import os
import struct
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest
from test_edges import IMAGES, SAMPLES, one_line_error, yonosplat

from yonosplat.core import GaussianScene
from yonosplat.errors import CheckpointError, InputError
from yonosplat.worker import protocol

REPO = Path(__file__).resolve().parents[1]
WORKER = [sys.executable, "-m", "yonosplat.cli", "worker", "--preset", "tiny"]


def _scene(n: int = 300, seed: int = 0, degree: int = 1) -> GaussianScene:
    rng = np.random.default_rng(seed)
    quats = rng.normal(size=(n, 4))
    return GaussianScene(means=rng.normal(size=(n, 3)).astype(np.float32),
                         scales=rng.uniform(0.01, 0.2, (n, 3)).astype(np.float32),
                         rotations=(quats / np.linalg.norm(quats, axis=1, keepdims=True)).astype(np.float32),
                         opacities=rng.uniform(0.1, 0.9, n).astype(np.float32),
                         sh=rng.normal(scale=0.3, size=(n, (degree + 1) ** 2, 3)).astype(np.float32))


def _write(path: Path, scene: GaussianScene | None = None) -> Path:
    from yonosplat.io.formats import write_splats

    write_splats(path, scene or _scene())
    return path


# =============================================================================== 1: worker frames


def _frame(header, sizes=(), version: int = protocol.PROTOCOL_VERSION) -> bytes:
    text = header if isinstance(header, bytes) else json.dumps(header).encode()
    fixed = struct.pack("<4sHHII", protocol.MAGIC, version, 0, len(text), len(sizes))
    return fixed + text + b"".join(struct.pack("<Q", size) for size in sizes)


class _RawWorker:
    """A real worker process spoken to in raw bytes; every read has a deadline (no hang)."""

    def __init__(self):
        self.process = subprocess.Popen(WORKER, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        assert self.next().type == protocol.HELLO

    def send(self, data: bytes) -> None:
        self.process.stdin.write(data)
        self.process.stdin.flush()

    def next(self, timeout: float = 60):
        box = []
        reader = threading.Thread(target=lambda: box.append(protocol.read_message(self.process.stdout)), daemon=True)
        reader.start()
        reader.join(timeout)
        assert box, f"the worker sent nothing for {timeout} s (a hang)"
        return box[0]

    def reply(self, timeout: float = 120):
        """The next frame that is not progress or a heartbeat."""
        while True:
            message = self.next(timeout)
            if message is None or message.type not in (protocol.PROGRESS, protocol.HEARTBEAT):
                return message

    def close(self) -> int:
        try:
            self.process.stdin.close()
        except OSError:
            pass
        try:
            return self.process.wait(timeout=60)
        finally:
            self.process.kill()


@pytest.fixture(scope="module")
def raw_worker():
    worker = _RawWorker()
    yield worker
    worker.close()


def _arrays(meta: dict, sizes=(3,), payload=b"abc") -> bytes:
    return _frame({"type": "handshake", "id": 7, "protocol_version": 1, "arrays": meta}, sizes) + payload


# Frames that arrive whole but say something impossible: each gets an error, the worker goes on.
MALFORMED_FRAMES = {
    "arrays is a list": _frame({"type": "handshake", "id": 7, "arrays": []}),
    "arrays is a number": _frame({"type": "reconstruct", "id": 7, "arrays": 5}),
    "an array description is a string": _arrays({"a": "f4"}),
    "dtype of text": _arrays({"a": {"dtype": "<U1", "shape": [0], "payload": 0}}, (0,), b""),
    "dtype of objects": _arrays({"a": {"dtype": "O", "shape": [1], "payload": 0}}, (8,), b"\0" * 8),
    "dtype complex": _arrays({"a": {"dtype": "<c8", "shape": [1], "payload": 0}}, (8,), b"\0" * 8),
    "dtype unknown": _arrays({"a": {"dtype": "float99", "shape": [1], "payload": 0}}),
    "negative shape": _arrays({"a": {"dtype": "|u1", "shape": [-3], "payload": 0}}),
    "shape of strings": _arrays({"a": {"dtype": "|u1", "shape": ["3"], "payload": 0}}),
    "shape too big for memory": _arrays({"a": {"dtype": "|u1", "shape": [0, 1 << 62, 1 << 62], "payload": 0}},
                                        (0,), b""),
    "payload index past the end": _arrays({"a": {"dtype": "|u1", "shape": [3], "payload": 1}}),
    "negative payload index": _arrays({"a": {"dtype": "|u1", "shape": [3], "payload": -1}}),
    "payload index true": _arrays({"a": {"dtype": "|u1", "shape": [3], "payload": True}}),
    "bytes that do not fill the shape": _arrays({"a": {"dtype": "<f4", "shape": [2], "payload": 0}}),
    "blobs is a string": _frame({"type": "reconstruct", "id": 7, "blobs": "0"}, (3,)) + b"abc",
    "blob index past the end": _frame({"type": "reconstruct", "id": 7, "blobs": [4]}, (3,)) + b"abc",
    "JSON nested a million deep": _frame(b"[" * 1_000_000 + b"]" * 1_000_000),
    "JSON that is a list": _frame(b"[1, 2, 3]"),
    "JSON without a type": _frame({"id": 7}),
    "type that is a number": _frame({"type": 5, "id": 7}),
    "header that is not UTF-8": _frame(b'{"type": "\xff\xfe"}'),
    "header that is not JSON": _frame(b"{type: handshake}", (3,)) + b"abc",
    "unknown request type": _frame({"type": "result", "id": 7}),
    "reconstruct without names": _frame({"type": "reconstruct", "id": 7, "blobs": [0]}, (3,)) + b"abc",
    "names that are not strings": _frame({"type": "reconstruct", "id": 7, "names": [{}], "blobs": [0]}, (3,)) + b"abc",
    "options that are a list": _frame({"type": "reconstruct", "id": 7, "names": ["a.png"], "blobs": [0],
                                       "options": [1, 2]}, (3,)) + b"abc",
    "prune threshold NaN": _frame(b'{"type": "reconstruct", "id": 7, "names": ["a.png"], "blobs": [0], '
                                  b'"options": {"prune_threshold": NaN}}', (3,)) + b"abc",
    "prune threshold 2": _frame({"type": "reconstruct", "id": 7, "names": ["a.png"], "blobs": [0],
                                 "options": {"prune_threshold": 2}}, (3,)) + b"abc",
    "prune threshold a string": _frame({"type": "reconstruct", "id": 7, "names": ["a.png"], "blobs": [0],
                                        "options": {"prune_threshold": "0.1"}}, (3,)) + b"abc",
    "include_images not a bool": _frame({"type": "reconstruct", "id": 7, "names": ["a.png"], "blobs": [0],
                                         "options": {"include_images": "yes"}}, (3,)) + b"abc",
    "an image that is not an image": _frame({"type": "reconstruct", "id": 7, "names": ["a.png"], "blobs": [0]},
                                            (3,)) + b"abc",
}


@pytest.mark.parametrize("case", sorted(MALFORMED_FRAMES))
def test_every_malformed_frame_gets_an_error_and_the_worker_stays_up(raw_worker, case):
    raw_worker.send(MALFORMED_FRAMES[case])
    reply = raw_worker.reply()
    assert reply is not None and reply.type == protocol.ERROR, case
    assert reply.get("user_error") is True and not reply.get("fatal"), reply.fields  # not a crash, not a bug
    assert "\n" not in reply.get("message") and reply.get("message")
    raw_worker.send(_frame({"type": "handshake", "id": 99, "protocol_version": 1}))
    answer = raw_worker.reply()
    assert answer.type == protocol.INFO and answer.get("id") == 99, "the worker did not survive " + case


@pytest.mark.parametrize("sizes", [(1 << 40,), (1 << 33, 1 << 33, 1 << 33), (2**64 - 1,)])
def test_payload_sizes_beyond_the_limit_are_refused_from_the_header_alone(sizes):
    worker = _RawWorker()
    try:
        worker.send(_frame({"type": "reconstruct", "id": 5, "names": ["a"] * len(sizes)}, sizes))  # no payload follows
        reply = worker.next(timeout=60)
        assert reply.type == protocol.ERROR and reply.get("fatal") and reply.get("id") == 5
        assert "refused" in reply.get("message") and str(protocol.MAX_PAYLOAD_BYTES) in reply.get("message")
    finally:
        assert worker.close() == 3  # the stream is out of step: the worker says so and stops


def test_a_request_sent_just_before_eof_still_gets_its_reply():
    from test_worker import _encoded, _test_images

    # A handshake as the only request, then a reconstruction after a handshake (one request at a time).
    worker = _RawWorker()
    worker.send(_frame({"type": "handshake", "id": 1, "protocol_version": 1}))
    worker.process.stdin.close()  # the client is done writing, but still reads
    assert (lambda r: (r.type, r.get("id")))(worker.reply()) == (protocol.INFO, 1)
    assert worker.close() == 0
    worker = _RawWorker()
    worker.send(_frame({"type": "handshake", "id": 1, "protocol_version": 1}))
    assert worker.reply().type == protocol.INFO
    names, blobs = zip(*_encoded(_test_images(2)))
    message = protocol.Message(protocol.RECONSTRUCT, {"id": 2, "names": list(names)}, blobs=list(blobs))
    head, payloads = protocol.encode_message(message)
    worker.send(head + b"".join(bytes(p) for p in payloads))
    worker.process.stdin.close()
    reply = worker.reply()
    assert (reply.type, reply.get("id")) == (protocol.RESULT, 2)
    assert protocol.message_to_reconstruction(reply).num_views == 2
    assert worker.close() == 0


# =============================================================================== 2: checkpoint configs


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    import yonosplat
    from yonosplat.checkpoint import save_checkpoint

    folder = tmp_path_factory.mktemp("checkpoint")
    save_checkpoint(yonosplat.load_model(preset="tiny", device="cpu"), folder / "good.safetensors")
    return folder / "good.safetensors"


def _with_config(tmp_path: Path, checkpoint: Path, change) -> Path:
    """A copy of the checkpoint whose JSON config ``change(document)`` edited."""
    tensors = tmp_path / "hostile.safetensors"
    tensors.write_bytes(checkpoint.read_bytes())
    document = json.loads(checkpoint.with_suffix(".json").read_text())
    change(document)
    tensors.with_suffix(".json").write_text(json.dumps(document))
    return tensors


def _set(field, value):
    return lambda document: document["config"].__setitem__(field, value)


HOSTILE_CONFIGS = {
    "encoder_depth 3000000": (_set("encoder_depth", 3_000_000), "encoder_depth"),
    "decoder_depth 10**9": (_set("decoder_depth", 10**9), "decoder_depth"),
    "patch_size 0": (_set("patch_size", 0), "patch_size"),
    "patch_size -14": (_set("patch_size", -14), "patch_size"),
    "embed_dim 1.5": (_set("embed_dim", 1.5), "embed_dim"),
    "embed_dim a string": (_set("embed_dim", "64"), "embed_dim"),
    "heads that do not divide": (_set("decoder_heads", 3), "decoder_heads"),
    "mlp_ratio NaN": (_set("mlp_ratio", float("nan")), "mlp_ratio"),
    "scale_max infinite": (_set("scale_max", float("inf")), "scale_max"),
    "sh_degree 7": (_set("sh_degree", 7), "sh_degree"),
    "upsample 0": (_set("upsample", 0), "upsample"),
    "encoder_depth true": (_set("encoder_depth", True), "encoder_depth"),
    "image_size of one number": (_set("image_size", [224]), "image_size"),
    "image_size not a patch multiple": (_set("image_size", [225, 224]), "image_size"),
    "name a number": (_set("name", 12), "name"),
    "config a list": (lambda d: d.__setitem__("config", [1, 2]), "config"),
    "document a list": (lambda d: (d.clear(), d.update({"format": "yonosplat", "config": None})), "config"),
    "one encoder block more than the tensors": (_set("encoder_depth", 3), "encoder_depth 3"),
    "another width than the tensors": (_set("embed_dim", 128), "embed_dim 128"),
}


@pytest.mark.parametrize("case", sorted(HOSTILE_CONFIGS))
def test_checkpoint_configs_are_checked_before_anything_is_built(tmp_path, checkpoint, case):
    from yonosplat.checkpoint import load_checkpoint

    change, fragment = HOSTILE_CONFIGS[case]
    path = _with_config(tmp_path, checkpoint, change)
    with pytest.raises(CheckpointError, match="hostile") as caught:
        load_checkpoint(path)
    assert fragment in str(caught.value)


@pytest.mark.parametrize("change, fragment", [
    (lambda t: t.__setitem__(0, float("nan")), "NaN or infinite"),
    (lambda t: t.__setitem__(-1, float("inf")), "NaN or infinite"),
    ("int64", "of another number type"),
    ("bool", "of another number type"),
])
def test_checkpoint_tensors_of_the_wrong_type_or_value_are_named(tmp_path, checkpoint, change, fragment):
    import torch
    from safetensors.torch import load_file, save_file

    from yonosplat.checkpoint import load_checkpoint

    path = _with_config(tmp_path, checkpoint, lambda document: None)
    tensors = load_file(str(path))
    name = "backbone.encoder.patch_embed.proj.bias"
    if isinstance(change, str):
        tensors[name] = tensors[name].to(getattr(torch, change))
    else:
        change(tensors[name])
    save_file(tensors, str(path))
    with pytest.raises(CheckpointError, match="hostile.safetensors") as caught:
        load_checkpoint(path)
    assert fragment in str(caught.value) and name in str(caught.value)


def test_a_config_that_would_build_for_minutes_fails_at_once_on_the_command_line(tmp_path, checkpoint):
    path = _with_config(tmp_path, checkpoint, _set("encoder_depth", 3_000_000))
    done = yonosplat("reconstruct", *IMAGES, "--checkpoint", str(path), "--out", str(tmp_path / "out"), timeout=120)
    one_line_error(done, "hostile.json", "encoder_depth", "3000000")
    path.with_suffix(".json").write_text("[" * 100_000 + "]" * 100_000)
    done = yonosplat("reconstruct", *IMAGES, "--checkpoint", str(path), "--out", str(tmp_path / "out"), timeout=120)
    one_line_error(done, "hostile.json", "nested too deeply")
    assert not (tmp_path / "out").exists()


# =============================================================================== 3: headers that lie


def _ply_with_count(tmp_path: Path, name: str, count_text: str, ascii_format: bool = False) -> Path:
    from yonosplat.io.ply import write_ply

    path = tmp_path / name
    write_ply(path, _scene(20))
    raw = path.read_bytes()
    if ascii_format:  # the same numbers as text
        end = raw.index(b"end_header\n") + len(b"end_header\n")
        names = [line.split()[-1] for line in raw[:end].decode().splitlines() if line.startswith("property")]
        table = np.frombuffer(raw[end:], dtype="<f4").reshape(-1, len(names))
        header = raw[:end].decode().replace("binary_little_endian", "ascii").encode()
        raw = header + "".join(" ".join(f"{v:.6g}" for v in row) + "\n" for row in table).encode()
    path.write_bytes(raw.replace(b"element vertex 20\n", f"element vertex {count_text}\n".encode(), 1))
    return path


@pytest.mark.parametrize("count, fragment", [("-1", "negative count"), ("-20", "negative count"),
                                             ("19", "longer than its header says"), ("0", "longer than its header"),
                                             ("21", "truncated"), ("1000000000000", "truncated"),
                                             ("2e3", "malformed")])
@pytest.mark.parametrize("ascii_format", [False, True], ids=["binary", "ascii"])
def test_ply_vertex_counts_that_lie_are_named(tmp_path, count, fragment, ascii_format):
    from yonosplat.io.formats import read_splats

    path = _ply_with_count(tmp_path, "lying.ply", count, ascii_format)
    with pytest.raises(InputError, match="lying.ply") as caught:
        read_splats(path)
    assert fragment in str(caught.value)


def test_ply_headers_that_lie_fail_on_the_command_line_with_one_line(tmp_path):
    path = _ply_with_count(tmp_path, "lying.ply", "-1")
    one_line_error(yonosplat("convert", str(path), str(tmp_path / "out.spz")), "lying.ply", "negative count")
    raw = _ply_with_count(tmp_path, "other.ply", "20").read_bytes()
    path.write_bytes(raw.replace(b"element vertex 20\n", b"element chunk 5\nproperty float a\nelement vertex 20\n"))
    one_line_error(yonosplat("convert", str(path), str(tmp_path / "out.spz")), "lying.ply", "truncated")
    path.write_bytes(raw.replace(b"property float x\n", b"property float x\nproperty float x\n"))
    one_line_error(yonosplat("convert", str(path), str(tmp_path / "out.spz")), "lying.ply", "twice")
    assert not (tmp_path / "out.spz").exists()


def _compressed_ply(tmp_path: Path, edit) -> Path:
    raw = _write(tmp_path / "good.compressed.ply", _scene(600)).read_bytes()
    path = tmp_path / "lying.compressed.ply"
    path.write_bytes(edit(raw))
    return path


def _nan_in_first_chunk(raw: bytes) -> bytes:
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    return raw[:end] + struct.pack("<f", float("nan")) + raw[end + 4:]


@pytest.mark.parametrize("edit, fragment", [
    (lambda raw: raw.replace(b"element vertex 600", b"element vertex 6000", 1), "truncated"),
    (lambda raw: raw.replace(b"element vertex 600", b"element vertex 599", 1), "longer than its header says"),
    (lambda raw: raw.replace(b"element vertex 600", b"element vertex -600", 1), "negative count"),
    (lambda raw: raw.replace(b"element chunk 3", b"element chunk 4000000000", 1), "truncated"),
    (lambda raw: raw.replace(b"element sh 600", b"element sh 599", 1), "longer than its header says"),
    (lambda raw: raw[: len(raw) - 100], "truncated"),
    (_nan_in_first_chunk, "NaN or infinite"),
])
def test_compressed_ply_headers_that_lie_are_named(tmp_path, edit, fragment):
    from yonosplat.io.formats import read_splats

    with pytest.raises(InputError, match="lying.compressed.ply") as caught:
        read_splats(_compressed_ply(tmp_path, edit))
    assert fragment in str(caught.value)


def _spz_header(count: int, degree: int = 0, version: int = 3) -> bytes:
    from yonosplat.io.spz import SPZ_MAGIC

    return struct.pack("<IIIBBBB", SPZ_MAGIC, version, count, degree, 12, 0, 0)


def test_an_spz_claiming_two_billion_points_is_refused_before_it_is_inflated(tmp_path):
    # 10 MiB of zeros behind the header: inflating it all first would take gigabytes.
    path = tmp_path / "claims.spz"
    path.write_bytes(gzip.compress(_spz_header(1 << 31) + bytes(10 << 20)))
    script = textwrap.dedent(f"""
        from yonosplat.io.spz import read_spz
        try:
            read_spz({str(path)!r})
        except Exception as exc:
            print(type(exc).__name__, exc)
        peak = [line for line in open("/proc/self/status") if line.startswith("VmHWM")][0]
        print(int(peak.split()[1]) // 1024)  # this process's own peak: ru_maxrss keeps pytest's over the exec
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    error, peak_mib = done.stdout.strip().splitlines()
    assert error.startswith("InputError") and "claims.spz" in error and "2,147,483,648 splats" in error
    assert int(peak_mib) < 400, f"{peak_mib} MiB to refuse a 10 KiB file"


@pytest.mark.parametrize("data, fragment", [
    (lambda: gzip.compress(_spz_header(1000)) , "promises 1,000 splats"),
    (lambda: gzip.compress(_spz_header(10, degree=3) + bytes(10 * 56)), "promises 10 splats"),
    (lambda: gzip.compress(_spz_header(2) + bytes(2 * 20 + 5)), "goes on past"),
    (lambda: gzip.compress(_spz_header(1 << 26 + 1)), "more than a file"),
    (lambda: gzip.compress(_spz_header(2) + bytes(40))[:-6], "truncated"),
    (lambda: gzip.compress(_spz_header(2) + bytes(40))[:-8] + b"\0" * 8, "not an SPZ file"),
    (lambda: _spz_header(1 << 31, version=4) + bytes(16) + bytes(200), "more than a file"),
])
def test_spz_headers_that_lie_are_named(tmp_path, data, fragment):
    from yonosplat.io.formats import read_splats

    path = tmp_path / "lying.spz"
    path.write_bytes(data())
    with pytest.raises(InputError, match="lying.spz") as caught:
        read_splats(path)
    assert fragment in str(caught.value)


def test_splat_files_of_broken_length_or_values_are_named(tmp_path):
    from yonosplat.io.formats import read_splats

    raw = bytearray(_write(tmp_path / "good.splat").read_bytes())
    path = tmp_path / "lying.splat"
    for data, fragment in ((raw[:-5], "not a whole number"), (raw + b"\0", "not a whole number"),
                           (raw[:12] + struct.pack("<f", float("inf")) + raw[16:], "NaN or infinite"),
                           (raw[:12] + struct.pack("<f", -1.0) + raw[16:], "negative scale")):
        path.write_bytes(bytes(data))
        with pytest.raises(InputError, match="lying.splat") as caught:
            read_splats(path)
        assert fragment in str(caught.value)


# =============================================================================== 4: writers


@pytest.mark.parametrize("attribute, value", [("means", np.nan), ("scales", np.inf), ("rotations", np.nan),
                                              ("opacities", -np.inf), ("sh", np.nan), ("scales", -0.5)])
@pytest.mark.parametrize("extension", [".ply", ".compressed.ply", ".spz", ".splat"])
def test_every_writer_refuses_what_no_reader_accepts(tmp_path, attribute, value, extension):
    from yonosplat.io.formats import write_splats

    scene = _scene(300)
    getattr(scene, attribute)[7] = value
    target = tmp_path / f"out{extension}"
    with pytest.raises(InputError, match=f"out{extension}: cannot write") as caught:
        write_splats(target, scene)
    assert "Gaussian 7" in str(caught.value) and "nothing was written" in str(caught.value)
    assert not target.exists() and not list(tmp_path.iterdir())  # not even a temporary file


@pytest.mark.parametrize("target", ["out.spz", "out.splat", "out.ply", "again.compressed.ply"])
def test_convert_of_a_compressed_ply_with_nan_positions_writes_nothing(tmp_path, target):
    source = _compressed_ply(tmp_path, _nan_in_first_chunk)
    one_line_error(yonosplat("convert", str(source), str(tmp_path / target)), "lying.compressed.ply", "NaN")
    assert not (tmp_path / target).exists()


def test_whatever_a_writer_accepts_its_reader_reads_back(tmp_path):
    from yonosplat.io.formats import read_splats, write_splats

    scene = _scene(300, degree=3)
    scene.scales[0] = 0.0  # the edge values a writer takes: zero size, opacities 0 and 1, huge colours
    scene.opacities[1], scene.opacities[2] = 0.0, 1.0
    scene.sh[3] = 1e6
    for extension in (".ply", ".compressed.ply", ".spz", ".splat"):
        write_splats(tmp_path / f"edge{extension}", scene)
        assert read_splats(tmp_path / f"edge{extension}").num_gaussians == 300, extension


# =============================================================================== 5: cameras


def _transforms(tmp_path: Path, frame_changes: dict | None = None, top_changes: dict | None = None,
                names=("view_00.jpg", "view_03.jpg")) -> Path:
    meta = {"fl_x": 300.0, "fl_y": 300.0, "cx": 160.0, "cy": 120.0, "w": 320, "h": 240, "frames": []}
    meta.update(top_changes or {})
    for i, name in enumerate(names):
        c2w = np.eye(4)
        c2w[0, 3] = 0.1 * i
        meta["frames"].append({"file_path": name, "transform_matrix": c2w.tolist()})
    if frame_changes:
        meta["frames"][1].update(frame_changes)
    path = tmp_path / "cams.json"
    path.write_text(json.dumps(meta))  # NaN and Infinity as Python's json writes them
    return path


IMPOSSIBLE_CAMERAS = {
    "camera_angle_x 0 without fl_x": ({"fl_x": None, "camera_angle_x": 0}, "camera_angle_x"),
    "camera_angle_x pi": ({"fl_x": None, "camera_angle_x": 3.141592653589793}, "camera_angle_x"),
    "camera_angle_x negative": ({"fl_x": None, "camera_angle_x": -1.0}, "camera_angle_x"),
    "camera_angle_x NaN": ({"fl_x": None, "camera_angle_x": float("nan")}, "camera_angle_x"),
    "camera_angle_y 0": ({"camera_angle_y": 0, "fl_y": None}, "camera_angle_y"),
    "fl_x 0": ({"fl_x": 0}, "fl_x"),
    "fl_x negative": ({"fl_x": -300}, "fl_x"),
    "fl_x 1e300": ({"fl_x": 1e300}, "fl_x"),
    "fl_x 1e-300": ({"fl_x": 1e-300}, "fl_x"),
    "fl_y infinite": ({"fl_y": float("inf")}, "fl_y"),
    "fl_x a string": ({"fl_x": "300"}, "fl_x"),
    "fl_x true": ({"fl_x": True}, "fl_x"),
    "cx far outside": ({"cx": 1e9}, "cx"),
    "cy NaN": ({"cy": float("nan")}, "cy"),
    "w 0": ({"w": 0}, "w=0"),
    "h negative": ({"h": -240}, "h=-240"),
    "w fractional": ({"w": 320.5}, "w=320.5"),
    "w a billion": ({"w": 10**9}, "w=1000000000"),
    "transform with NaN": ({"transform_matrix": [[float("nan")] * 4] * 4}, "NaN"),
    "transform that scales": ({"transform_matrix": (np.eye(4) * [2, 2, 2, 1]).tolist()}, "not a rigid"),
    "transform 2x2": ({"transform_matrix": [[1, 0], [0, 1]]}, "4x4"),
    "transform of strings": ({"transform_matrix": "identity"}, "transform_matrix"),
    "camera 1e12 away": ({"transform_matrix": [[1, 0, 0, 1e12], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
                         "from the origin"),
    "file_path a number": ({"file_path": 5}, "file_path"),
}


def _impossible(tmp_path: Path, case: str) -> Path:
    change, _ = IMPOSSIBLE_CAMERAS[case]
    path = _transforms(tmp_path, {k: v for k, v in change.items() if v is not None})
    meta = json.loads(path.read_text())
    for key, value in change.items():
        if value is None:  # frame 1 lacks it, so the other key is its only source; frame 0 keeps it
            meta["frames"][0][key] = meta.pop(key)
    path.write_text(json.dumps(meta))
    return path


@pytest.mark.parametrize("case", sorted(IMPOSSIBLE_CAMERAS))
def test_impossible_cameras_are_named_by_file_and_frame_when_read(tmp_path, case):
    from yonosplat.io.cameras import read_transforms

    with pytest.raises(InputError) as caught:
        read_transforms(_impossible(tmp_path, case))
    message = str(caught.value)
    assert "cams.json, frame 1" in message and IMPOSSIBLE_CAMERAS[case][1] in message, message


@pytest.mark.parametrize("case", ["camera_angle_x 0 without fl_x", "fl_x 1e300", "w 0", "camera 1e12 away"])
def test_reconstruct_and_render_refuse_impossible_cameras_before_the_work(tmp_path, case):
    cameras = _impossible(tmp_path, case)
    done = yonosplat("reconstruct", *IMAGES, "--cameras", str(cameras), "--preset", "tiny",
                     "--out", str(tmp_path / "out"))
    line = one_line_error(done, "cams.json, frame 1 (view_03.jpg)")
    assert ".partial" not in line and not (tmp_path / "out").exists()
    ply = _write(tmp_path / "scene.ply")
    done = yonosplat("render", "--ply", str(ply), "--cameras", str(cameras), "--out", str(tmp_path / "frames"))
    one_line_error(done, "cams.json, frame 1 (view_03.jpg)")
    assert not (tmp_path / "frames").exists()


def test_impossible_colmap_cameras_are_named_by_line(tmp_path):
    from yonosplat.io.cameras import read_colmap_text

    images = "1 1 0 0 0 0 0 0 1 a.png\n\n"
    for camera, fragment in (("1 PINHOLE 64 48 0 50 32 24", "fx=0.0"), ("1 PINHOLE 0 48 50 50 32 24", "w=0"),
                             ("1 SIMPLE_PINHOLE 64 48 1e300 32 24", "fx=1e+300"),
                             ("1 PINHOLE 64 48 50 50 1e9 24", "cx=")):
        (tmp_path / "cameras.txt").write_text(camera + "\n")
        (tmp_path / "images.txt").write_text(images)
        with pytest.raises(InputError, match=r"cameras.txt line 1 \(camera 1\)") as caught:
            read_colmap_text(tmp_path)
        assert fragment in str(caught.value)
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 64 48 50 50 32 24\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 1e12 0 0 1 a.png\n\n")
    with pytest.raises(InputError, match=r"images.txt line 1 \(a.png\): the camera sits"):
        read_colmap_text(tmp_path)


def test_known_intrinsics_from_the_api_are_checked_against_the_image(tmp_path):
    import yonosplat

    model = yonosplat.load_model(preset="tiny", device="cpu")
    for fx, fragment in ((1e300, "focal length fx"), (1e-9, "focal length fx")):
        K = np.array([[[fx, 0, 160], [0, 300, 120], [0, 0, 1]]] * 2, dtype=np.float64)
        with pytest.raises(InputError, match=fragment):
            yonosplat.reconstruct(model, IMAGES, intrinsics=K)


# =============================================================================== 6: outputs


def _needs_root_tools(*command: str) -> None:
    probe = subprocess.run(list(command), capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"{' '.join(command[:2])} is not allowed here: {probe.stderr.strip()}")


def test_an_out_that_is_a_mount_point_fails_before_the_work(tmp_path):
    out = tmp_path / "mounted"
    out.mkdir()
    _needs_root_tools("mount", "-t", "tmpfs", "-o", "size=8m", "none", str(out))
    try:
        done = yonosplat("reconstruct", *IMAGES, "--preset", "tiny", "--out", str(out))
        one_line_error(done, str(out), "mount point")
        assert "Gaussian" not in done.stdout  # nothing ran
        assert [p.name for p in tmp_path.iterdir()] == ["mounted"]
    finally:
        subprocess.run(["umount", str(out)], check=True)


@pytest.mark.parametrize("flag", ["+i", "+a"])
def test_an_immutable_empty_out_fails_before_the_work(tmp_path, flag):
    out = tmp_path / "frozen"
    out.mkdir()
    _needs_root_tools("chattr", flag, str(out))
    try:
        done = yonosplat("reconstruct", *IMAGES, "--preset", "tiny", "--out", str(out))
        one_line_error(done, str(out), "immutable or append-only")
        assert "Gaussian" not in done.stdout
    finally:
        subprocess.run(["chattr", flag.replace("+", "-"), str(out)], check=True)
    assert [p.name for p in tmp_path.iterdir()] == ["frozen"]


def test_folder_names_are_never_globs(tmp_path):
    # Killed runs' staging folders: one of this output, one of another output whose name the first matches as a glob.
    (tmp_path / ".scan [2024].k1ll3d_0.partial").mkdir()
    (tmp_path / ".a*b.k1ll3d_0.partial").mkdir()
    (tmp_path / ".ab.k1ll3d_0.partial").mkdir()
    ply = _write(tmp_path / "scene.ply")
    cameras = _transforms(tmp_path)
    for name in ("scan [2024]", "a*", "a?", "[ab]"):
        for _ in range(2):  # the second run replaces the first set
            done = yonosplat("render", "--ply", str(ply), "--cameras", str(cameras), "--out", str(tmp_path / name))
            assert done.returncode == 0, done.stderr
        assert sorted(p.name for p in (tmp_path / name).iterdir()) == ["view_00.png", "view_03.png"]
    left = sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("."))
    assert left == [".a*b.k1ll3d_0.partial", ".ab.k1ll3d_0.partial"]  # ours cleaned, the others' untouched


def test_the_output_folder_keeps_its_mode_or_the_umasks(tmp_path):
    ply = _write(tmp_path / "scene.ply")
    cameras = _transforms(tmp_path)
    kept = tmp_path / "kept"
    kept.mkdir()
    os.chmod(kept, 0o751)
    done = yonosplat("render", "--ply", str(ply), "--cameras", str(cameras), "--out", str(kept))
    assert done.returncode == 0, done.stderr
    assert oct(kept.stat().st_mode & 0o777) == oct(0o751)
    script = ("import os, sys; os.umask(0o027); from yonosplat.cli import main; "
              f"sys.exit(main(['render', '--ply', {str(ply)!r}, '--cameras', {str(cameras)!r}, "
              f"'--out', {str(tmp_path / 'new')!r}]))")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert oct((tmp_path / "new").stat().st_mode & 0o777) == oct(0o750)


# =============================================================================== 7: option values


@pytest.fixture(scope="module")
def previous_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("previous") / "out"
    done = yonosplat("reconstruct", *IMAGES, "--preset", "tiny", "--out", str(out))
    assert done.returncode == 0, done.stderr
    return out


@pytest.mark.parametrize("option", [("--prune", "-1"), ("--prune", "nan"), ("--prune", "2"), ("--prune", "1"),
                                    ("--prune", "inf"), ("--prune", "0x1"), ("--refine", "-5"),
                                    ("--refine", "1.5"), ("--refine", "nan"), ("--views", "0"), ("--views", "-3"),
                                    ("--views", "1e3"), ("--views", "129"), ("--refine", "10001")])
def test_out_of_range_options_are_refused_and_the_previous_set_stays(previous_set, option):
    before = (previous_set / "gaussians.ply").read_bytes()
    done = yonosplat("reconstruct", *IMAGES, "--preset", "tiny", "--out", str(previous_set), *option)
    line = one_line_error(done, f"argument {option[0]}", repr(option[1]))
    assert "[" in line or "whole number" in line  # the range is in the message
    assert (previous_set / "gaussians.ply").read_bytes() == before


def test_training_options_must_be_finite(tmp_path):
    done = yonosplat("train", "--steps", "5", "--lr", "nan", "--clip", "inf", "--flip=-inf", "--preset", "tiny",
                     "--data", str(tmp_path), "--out", str(tmp_path / "run"))
    one_line_error(done, "--lr must be a finite number", "--clip must be a finite", "--flip must be a finite")
    assert not (tmp_path / "run").exists()


def test_the_worker_the_api_and_the_addon_share_the_ranges():
    import yonosplat
    from yonosplat.options import RANGES

    from yonosplat_addon import runner

    model = yonosplat.load_model(preset="tiny", device="cpu")
    for value in (-1, 1.0, 2, float("nan"), float("inf"), "0.1", True, None):
        with pytest.raises(InputError, match="prune_threshold"):
            yonosplat.reconstruct(model, IMAGES, prune_threshold=value)
        with pytest.raises(InputError, match="Prune Below"):
            runner.run_reconstruction(runner.ReconstructionRequest(inputs=IMAGES, prune_threshold=value, preset="tiny"))
        with pytest.raises(InputError, match="reconstruct option prune_threshold"):  # what the worker calls
            RANGES["prune_threshold"].check(value, "reconstruct option prune_threshold")
    with pytest.raises(InputError, match="Views"):
        runner.run_reconstruction(runner.ReconstructionRequest(inputs=IMAGES, views=-2, preset="tiny"))
    low, high = RANGES["prune_threshold"].blender_limits
    assert low == 0.0 and high < 1.0 and RANGES["prune_threshold"].check(high) == high


# =============================================================================== 8: messages


def test_debug_is_accepted_before_and_after_the_command(tmp_path):
    for args in (["--debug", "reconstruct"], ["reconstruct", "--debug"], ["convert", "a.ply", "b.spz", "--debug"]):
        done = yonosplat(*args)
        assert "unrecognized arguments" not in done.stderr, done.stderr
        assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr


@pytest.mark.parametrize("args", [
    ("reconstruct",), ("reconstruct", "--views"), ("render", "--ply"), ("convert",), ("nonsense",),
    ("reconstruct", "x.jpg", "--out", "o", "--format", "exe"), ("train", "--steps", "many"),
    ("convert", "missing.ply", "out.spz"), ("convert", "a.ply", "b.unknown"),
])
def test_every_error_is_one_line(args):
    done = yonosplat(*args)
    assert done.returncode == 2, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr, done.stderr


def test_permission_denied_is_not_called_corrupt(tmp_path):
    image = tmp_path / "view.jpg"
    image.write_bytes((SAMPLES / "view_00.jpg").read_bytes())
    ply = _write(tmp_path / "scene.ply")
    checkpoint = tmp_path / "model.safetensors"
    checkpoint.write_bytes(b"\0" * 64)
    checkpoint.with_suffix(".json").write_text("{}")
    for path in (image, ply, checkpoint, checkpoint.with_suffix(".json")):
        os.chmod(path, 0)
    prefix: tuple[str, ...] = ()
    if os.geteuid() == 0:  # root reads anything: run as a root that lacks the capability to
        drop = "-dac_override,-dac_read_search"
        prefix = ("setpriv", "--bounding-set", drop, "--inh-caps", drop)
        _needs_root_tools(*prefix, "true")
    for args, name in ((["reconstruct", str(image), str(image), "--preset", "tiny", "--out", str(tmp_path / "o")],
                        "view.jpg"),
                       (["convert", str(ply), str(tmp_path / "out.spz")], "scene.ply"),
                       (["render", "--ply", str(ply), "--cameras", str(ply), "--out", str(tmp_path / "r")],
                        "scene.ply"),
                       (["reconstruct", *IMAGES, "--checkpoint", str(checkpoint), "--out", str(tmp_path / "o")],
                        "model.json")):
        line = one_line_error(yonosplat(*args, prefix=prefix), name, "permission denied")
        assert "corrupt" not in line and "truncated" not in line, line


def test_a_full_disk_names_the_path(tmp_path):
    disk = tmp_path / "small"
    disk.mkdir()
    _needs_root_tools("mount", "-t", "tmpfs", "-o", "size=64k", "none", str(disk))
    try:
        source = _write(tmp_path / "big.ply", _scene(20_000))
        for target in ("out.spz", "out.splat", "out.ply"):
            done = yonosplat("convert", str(source), str(disk / target))
            one_line_error(done, str(disk / target), "No space left", "free some space")
            assert not list(disk.iterdir())  # no temporary file is left either
    finally:
        subprocess.run(["umount", str(disk)], check=True)


def test_addon_messages_name_panel_fields_not_flags():
    from yonosplat_addon import reporting

    video = InputError("cannot decode frame 9 of video v.mp4: ...; re-encode it or use fewer views (--views)")
    assert reporting.failure(video) == ("ERROR", video.args[0].replace("--views", "Views"))
    assert "--views" in reporting.failure(video, in_panel_words=False)[1]  # the batch command keeps its flags
    device = InputError("--device cuda: this torch build sees no CUDA GPU; use --device cpu")
    assert reporting.failure(device)[1] == "Device cuda: this torch build sees no CUDA GPU; use Device cpu"
    unknown = InputError("a file named --weird-name.png")
    assert reporting.failure(unknown)[1] == "a file named --weird-name.png"


# =============================================================================== the add-on, in Blender

_BLENDER_SCRIPT = """
import json, math, sys
from pathlib import Path

sys.path[:0] = [{repo!r}, {backend!r}, {tests!r}]
import bpy
import yonosplat_addon
from scenario_log import error_message

out = Path({out!r})
bpy.ops.wm.read_factory_settings(use_empty=True)
yonosplat_addon.register()

def snapshot():
    return {{kind: sorted(i.name for i in getattr(bpy.data, kind)) for kind in ("objects", "meshes", "cameras",
                                                                          "collections")}}

report = {{}}
bpy.ops.yonosplat.import_ply(filepath={ply!r}, splat_style="GEOMETRY_NODES")
obj = bpy.context.view_layer.objects.active
obj.data.vertices[5].co = (math.nan, 0.0, 0.0)
for key, extension in (("ply", ".ply"), ("compressed_ply", ".compressed.ply"), ("spz", ".spz"), ("splat", ".splat"),
                       ("sog", ".sog"), ("gltf", ".glb")):
    target = out / f"exported{{extension}}"
    message = error_message(getattr(bpy.ops.yonosplat, f"export_{{key}}"), filepath=str(target))
    report[key] = {{"message": message, "written": target.exists()}}
before = snapshot()
report["cameras"] = {{"message": error_message(bpy.ops.yonosplat.import_cameras, filepath={cameras!r}),
                     "unchanged": snapshot() == before}}
from yonosplat_addon import cli_command  # the batch command: the same ranges as the panel and the CLI
report["batch"] = [cli_command.main(["reconstruct", {image!r}, "--out", str(out / "x.blend"), *args])
                   for args in (["--prune-threshold", "1"], ["--prune-threshold", "nan"],
                                ["--preview-density", "0"], ["--preview-density", "2"], ["--views", "0"])]
report["blend_written"] = (out / "x.blend").exists()
(out / "report.json").write_text(json.dumps(report))
"""


def test_the_addon_refuses_to_export_non_finite_splats_and_to_import_impossible_cameras(tmp_path, run_bpy):
    ply = _write(tmp_path / "scene.ply")
    cameras = _impossible(tmp_path, "camera_angle_x 0 without fl_x")
    script = tmp_path / "hostile_blender.py"
    script.write_text(_BLENDER_SCRIPT.format(repo=str(REPO), backend=str(REPO / "backend"), tests=str(REPO / "tests"),
                                             out=str(tmp_path), ply=str(ply), cameras=str(cameras),
                                             image=IMAGES[0]))
    done = run_bpy(script, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads((tmp_path / "report.json").read_text())
    for key in ("ply", "compressed_ply", "spz", "splat", "sog", "gltf"):
        message = report[key]["message"]
        assert message and "object 'scene'" in message and "NaN or infinite" in message, (key, message)
        assert "Gaussian 5" in message and "\n" not in message.strip() and not report[key]["written"], key
    message = report["cameras"]["message"]
    assert message and "cams.json, frame 1" in message and "camera_angle_x" in message, message
    assert report["cameras"]["unchanged"]
    assert report["batch"] == [2] * 5 and not report["blend_written"]
