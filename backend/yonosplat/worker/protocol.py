"""The worker protocol: framed messages between the add-on (client) and `yonosplat worker`.

Numpy only, so the Blender side can import it without torch.

One frame on the wire::

    fixed header   16 bytes, little-endian:  magic b"YNSW" | version u16 | flags u16 (0)
                                             | JSON length u32 | payload count u32
    JSON header    UTF-8 object with at least "type"; arrays are described in it
    payload sizes  payload count x u64
    payloads       raw bytes, back to back

Numpy arrays travel as raw little-endian bytes; their dtype and shape sit in the JSON
header under "arrays" ({name: {"dtype", "shape", "payload"}}). Other binary data
(encoded JPEG/PNG images) travels as "blobs" (a list of payload indices).

Message types (client -> worker): handshake, reconstruct, cancel, shutdown.
(worker -> client): hello (sent unasked at start), info (handshake reply), progress,
heartbeat (about every second while busy), result, error, bye.
Requests carry an "id"; every reply to a request carries the same id.

An error carries "error_type" (the class name: InputError, CheckpointError, Cancelled or
ProtocolVersionError for the errors a user can act on), "message", "fatal", and
"user_error": false when it is a bug in the worker, whose "traceback" then comes along.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from typing import Any, BinaryIO, Callable

import numpy as np

from ..errors import YoNoSplatError
from ..reconstruction import Reconstruction

MAGIC = b"YNSW"
PROTOCOL_VERSION = 1

_FIXED = struct.Struct("<4sHHII")
FIXED_HEADER_SIZE = _FIXED.size  # 16
_SIZE = struct.Struct("<Q")

# Sanity limits: a corrupt length field must give an error, not a 40 GB allocation.
MAX_JSON_BYTES = 64 << 20
MAX_PAYLOADS = 4096
MAX_PAYLOAD_BYTES = 1 << 40
CHUNK_BYTES = 1 << 20  # reads and writes go in pieces so watchdogs see progress

# Message types.
HELLO = "hello"
HANDSHAKE = "handshake"
INFO = "info"
RECONSTRUCT = "reconstruct"
PROGRESS = "progress"
HEARTBEAT = "heartbeat"
RESULT = "result"
ERROR = "error"
CANCEL = "cancel"
SHUTDOWN = "shutdown"
BYE = "bye"


class WorkerError(YoNoSplatError):
    """The worker process could not be used: it failed to start, died, hung or misbehaved."""


class ProtocolError(WorkerError):
    """Bytes that are not a valid frame of this protocol (garbage, truncation, bad JSON)."""


class ProtocolVersionError(ProtocolError):
    """The two sides speak different protocol versions."""

    def __init__(self, theirs: int, ours: int, who: str = "the other side"):
        self.theirs, self.ours = theirs, ours
        super().__init__(
            f"{who} speaks worker protocol version {theirs}, but this side speaks version {ours}; "
            "install the same yonosplat version on both sides"
        )


@dataclass
class Message:
    """A decoded frame: its type, its JSON fields, its arrays and its blobs."""

    type: str
    fields: dict[str, Any] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    blobs: list[bytes] = field(default_factory=list)

    def get(self, key: str, default: Any = None) -> Any:
        return self.fields.get(key, default)


# --------------------------------------------------------------------------- writing


def _little_endian(array: np.ndarray) -> np.ndarray:
    array = np.asarray(array)
    if array.dtype.hasobject or array.dtype.fields is not None:
        raise TypeError(f"cannot send arrays of dtype {array.dtype}: only plain numeric arrays travel")
    if array.dtype.byteorder == ">" or (array.dtype.byteorder == "=" and not np.little_endian):
        array = array.astype(array.dtype.newbyteorder("<"))
    return np.ascontiguousarray(array)


def _dtype_name(dtype: np.dtype) -> str:
    # "<f4", "|u1": the byte order is explicit so the reader never guesses.
    return dtype.newbyteorder("<").str if dtype.itemsize > 1 else dtype.str


def encode_message(message: Message) -> tuple[bytes, list[memoryview]]:
    """The frame of ``message`` as (fixed header + JSON + size table, payload views)."""
    header = dict(message.fields)
    header["type"] = message.type
    payloads: list[memoryview] = []
    arrays_meta = {}
    for name, array in message.arrays.items():
        array = _little_endian(array)
        arrays_meta[name] = {"dtype": _dtype_name(array.dtype), "shape": list(array.shape), "payload": len(payloads)}
        payloads.append(memoryview(array.reshape(-1)).cast("B") if array.size else memoryview(b""))
    if arrays_meta:
        header["arrays"] = arrays_meta
    if message.blobs:
        header["blobs"] = list(range(len(payloads), len(payloads) + len(message.blobs)))
        payloads.extend(memoryview(blob).cast("B") for blob in message.blobs)
    text = json.dumps(header, default=_json_default, allow_nan=True).encode("utf-8")
    if len(text) > MAX_JSON_BYTES:
        raise ValueError(f"message header of {len(text)} bytes exceeds the limit of {MAX_JSON_BYTES}")
    head = _FIXED.pack(MAGIC, PROTOCOL_VERSION, 0, len(text), len(payloads))
    sizes = b"".join(_SIZE.pack(p.nbytes) for p in payloads)
    return head + text + sizes, payloads


def _json_default(value: Any) -> Any:
    # numpy scalars and small arrays in "info" dicts; anything else as its text.
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray) and value.size <= 64:
        return value.tolist()
    if isinstance(value, (set, tuple)):
        return list(value)
    return str(value)


def write_message(stream: BinaryIO, message: Message, on_progress: Callable[[], None] | None = None) -> None:
    """Write one frame and flush. ``on_progress`` is called after each chunk (for watchdogs)."""
    head, payloads = encode_message(message)
    stream.write(head)
    for payload in payloads:
        for start in range(0, payload.nbytes, CHUNK_BYTES):
            stream.write(payload[start : start + CHUNK_BYTES])
            if on_progress is not None:
                on_progress()
    stream.flush()


# --------------------------------------------------------------------------- reading


def _read_exact(stream: BinaryIO, size: int, what: str, on_progress: Callable[[], None] | None) -> bytearray:
    buffer = bytearray(size)
    view = memoryview(buffer)
    got = 0
    while got < size:
        n = stream.readinto(view[got : min(size, got + CHUNK_BYTES)])
        if not n:
            raise ProtocolError(f"stream ended in the middle of {what} ({got} of {size} bytes)")
        got += n
        if on_progress is not None:
            on_progress()
    return buffer


def _describe(data: bytes) -> str:
    return repr(bytes(data[:64]))


def read_message(stream: BinaryIO, on_progress: Callable[[], None] | None = None) -> Message | None:
    """Read one frame; None at a clean end of stream (before any byte of a frame).

    Raises ProtocolVersionError for another version, ProtocolError for anything malformed.
    """
    first = stream.read(FIXED_HEADER_SIZE)
    if not first:
        return None
    first = bytes(first)
    while len(first) < FIXED_HEADER_SIZE:
        more = stream.read(FIXED_HEADER_SIZE - len(first))
        if not more:
            if first[: len(MAGIC)] != MAGIC[: len(first)]:
                raise ProtocolError(f"received bytes that are not a worker frame: {_describe(first)}")
            raise ProtocolError(f"stream ended inside a frame header after {len(first)} bytes")
        first += more
    magic, version, _flags, json_size, count = _FIXED.unpack(first)
    if magic != MAGIC:
        raise ProtocolError(f"received bytes that are not a worker frame (expected {MAGIC!r}): {_describe(first)}")
    if version != PROTOCOL_VERSION:
        raise ProtocolVersionError(version, PROTOCOL_VERSION)
    if json_size > MAX_JSON_BYTES or count > MAX_PAYLOADS:
        raise ProtocolError(f"frame header announces {json_size} JSON bytes and {count} payloads: corrupt")
    text = _read_exact(stream, json_size, "a JSON header", on_progress)
    try:
        header = json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ProtocolError(f"frame header is not valid JSON ({exc}): {_describe(text)}") from None
    if not isinstance(header, dict) or not isinstance(header.get("type"), str):
        raise ProtocolError(f"frame header must be a JSON object with a 'type' string, got {_describe(text)}")
    table = _read_exact(stream, count * _SIZE.size, "the payload size table", on_progress)
    sizes = [_SIZE.unpack_from(table, i * _SIZE.size)[0] for i in range(count)]
    if any(size > MAX_PAYLOAD_BYTES for size in sizes):
        raise ProtocolError(f"frame announces a payload of {max(sizes)} bytes: corrupt")
    payloads = [_read_exact(stream, size, f"payload {i}", on_progress) for i, size in enumerate(sizes)]
    return _decode(header, payloads)


def _decode(header: dict, payloads: list[bytearray]) -> Message:
    kind = header.pop("type")
    arrays = {}
    try:
        for name, meta in header.pop("arrays", {}).items():
            dtype = np.dtype(meta["dtype"])
            shape = tuple(int(s) for s in meta["shape"])
            data = payloads[meta["payload"]]
            if dtype.hasobject or len(data) != dtype.itemsize * int(np.prod(shape, dtype=np.int64)):
                raise ProtocolError(f"array {name!r}: {len(data)} bytes do not hold {dtype} {shape}")
            # Frombuffer on a bytearray: writable, no copy. Native byte order for the caller.
            array = np.frombuffer(data, dtype=dtype).reshape(shape)
            arrays[name] = array if dtype.isnative else array.astype(dtype.newbyteorder("="))
        blobs = [bytes(payloads[i]) for i in header.pop("blobs", [])]
    except (KeyError, TypeError, IndexError, ValueError) as exc:
        if isinstance(exc, ProtocolError):
            raise
        raise ProtocolError(f"malformed array or blob description in a {kind!r} frame: {exc}") from None
    return Message(kind, header, arrays, blobs)


# --------------------------------------------------------------------------- reconstructions

_ARRAY_FIELDS = (
    "means",
    "scales",
    "rotations",
    "opacities",
    "sh",
    "view_index",
    "c2w",
    "intrinsics",
    "image_sizes",
    "predicted_focal",
    "model_intrinsics",
)


def reconstruction_to_message(rec: Reconstruction, request_id: Any, include_images: bool = True) -> Message:
    arrays = {name: getattr(rec, name) for name in _ARRAY_FIELDS}
    if include_images and rec.images is not None:
        arrays["images"] = rec.images
    fields = {
        "id": request_id,
        "model_size": list(rec.model_size),
        "sources": list(rec.sources),
        "poses_given": bool(rec.poses_given),
        "intrinsics_given": bool(rec.intrinsics_given),
        "info": rec.info,
    }
    return Message(RESULT, fields, arrays)


def message_to_reconstruction(message: Message) -> Reconstruction:
    missing = [name for name in _ARRAY_FIELDS if name not in message.arrays]
    if missing:
        raise ProtocolError(f"result message lacks the arrays {missing}")
    width, height = message.get("model_size", (0, 0))
    return Reconstruction(
        **{name: message.arrays[name] for name in _ARRAY_FIELDS},
        model_size=(int(width), int(height)),
        images=message.arrays.get("images"),
        sources=list(message.get("sources", [])),
        poses_given=bool(message.get("poses_given", False)),
        intrinsics_given=bool(message.get("intrinsics_given", False)),
        info=dict(message.get("info") or {}),
    )
