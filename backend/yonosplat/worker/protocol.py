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

from ..core import Cameras, GaussianScene
from ..errors import InputError, YoNoSplatError
from ..reconstruction import Reconstruction

MAGIC = b"YNSW"
PROTOCOL_VERSION = 1

_FIXED = struct.Struct("<4sHHII")
FIXED_HEADER_SIZE = _FIXED.size  # 16
_SIZE = struct.Struct("<Q")

# Limits, checked from the frame header before anything is read: a corrupt or hostile
# length field gets an error, not an allocation. The largest real payloads are a result's
# arrays (a few hundred MB for 32 views) and encoded images.
MAX_JSON_BYTES = 16 << 20
MAX_PAYLOADS = 4096
MAX_PAYLOAD_BYTES = 4 << 30
MAX_FRAME_BYTES = 16 << 30
FIRST_ALLOCATION = 64 << 20  # larger buffers grow as their bytes arrive
ARRAY_KINDS = "biuf"  # bool, signed and unsigned integers, floats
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
    """Bytes that are not a valid frame of this protocol (garbage, truncation, bad JSON).

    ``request_id``: the id of the request the frame carried, when it could be read."""

    def __init__(self, message: str, request_id: Any = None):
        super().__init__(message)
        self.request_id = request_id


class MalformedMessage(ProtocolError):
    """A frame that arrived whole but whose header or array descriptions are invalid; the
    stream is still in step, so the reader can answer it and go on."""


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


def _wire_dtype(dtype: np.dtype) -> str:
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
        arrays_meta[name] = {"dtype": _wire_dtype(array.dtype), "shape": list(array.shape), "payload": len(payloads)}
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
    # The buffer grows with the bytes that really arrive: a size field that lies costs no memory.
    buffer = bytearray(min(size, FIRST_ALLOCATION))
    view = memoryview(buffer)
    got = 0
    while got < size:
        if got == len(buffer):
            view.release()
            buffer += bytes(min(len(buffer), size - len(buffer)))
            view = memoryview(buffer)
        n = stream.readinto(view[got : min(len(buffer), got + CHUNK_BYTES)])
        if not n:
            raise ProtocolError(f"stream ended in the middle of {what} ({got} of {size} bytes)")
        got += n
        if on_progress is not None:
            on_progress()
    view.release()
    return buffer


def _describe(data: bytes) -> str:
    return repr(bytes(data[:64]))


def _parse_header(text: bytearray) -> tuple[dict | None, str | None]:
    """(header, None) or (None, what is wrong with it)."""
    try:
        header = json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        reason = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)
        return None, f"frame header is not valid JSON ({reason}): {_describe(text)}"
    if not isinstance(header, dict) or not isinstance(header.get("type"), str):
        return None, f"frame header must be a JSON object with a 'type' string, got {_describe(text)}"
    return header, None


def read_message(stream: BinaryIO, on_progress: Callable[[], None] | None = None) -> Message | None:
    """Read one frame; None at a clean end of stream (before any byte of a frame).

    Raises ProtocolVersionError for another version, MalformedMessage for a whole frame
    whose header or array descriptions are wrong (the stream is still in step: the reader
    may answer and go on), and ProtocolError for anything that leaves the stream out of
    step (garbage, truncation, sizes beyond the limits, which are refused before any
    payload byte is read or allocated).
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
        raise ProtocolError(f"frame header announces {json_size} JSON bytes and {count} payloads (limits "
                            f"{MAX_JSON_BYTES} and {MAX_PAYLOADS}): corrupt")
    text = _read_exact(stream, json_size, "a JSON header", on_progress)
    header, problem = _parse_header(text)
    request_id = header.get("id") if header is not None else None
    table = _read_exact(stream, count * _SIZE.size, "the payload size table", on_progress)
    sizes = [_SIZE.unpack_from(table, i * _SIZE.size)[0] for i in range(count)]
    if any(size > MAX_PAYLOAD_BYTES for size in sizes) or sum(sizes) > MAX_FRAME_BYTES:
        raise ProtocolError(f"frame announces payloads of {max(sizes)} bytes ({sum(sizes)} in all), beyond the "
                            f"limits of {MAX_PAYLOAD_BYTES} a payload and {MAX_FRAME_BYTES} a frame: refused",
                            request_id=request_id)
    payloads = [_read_exact(stream, size, f"payload {i}", on_progress) for i, size in enumerate(sizes)]
    if header is None:
        raise MalformedMessage(problem)
    return _message_from_frame(header, payloads)


def _payload(payloads: list[bytearray], index: Any, what: str) -> bytearray:
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(payloads):
        held = f"payloads 0 to {len(payloads) - 1}" if payloads else "no payloads"
        raise ValueError(f"{what} names payload {index!r}, but the frame has {held}")
    return payloads[index]


def _message_from_frame(header: dict, payloads: list[bytearray]) -> Message:
    kind = header.pop("type")
    request_id = header.get("id")
    arrays = {}
    try:
        described = header.pop("arrays", {})
        if not isinstance(described, dict):
            raise ValueError(f"'arrays' must be an object of name: description, got {type(described).__name__}")
        for name, meta in described.items():
            if not isinstance(meta, dict):
                raise ValueError(f"array {name!r}: its description must be an object")
            dtype = np.dtype(meta["dtype"])
            if dtype.kind not in ARRAY_KINDS or dtype.fields is not None or dtype.subdtype is not None:
                raise ValueError(f"array {name!r}: dtype {dtype} is not a plain number type")
            shape = meta["shape"]
            if not isinstance(shape, list) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                                                      for s in shape):
                raise ValueError(f"array {name!r}: shape {shape!r} is not a list of sizes >= 0")
            data = _payload(payloads, meta["payload"], f"array {name!r}")
            if len(data) != dtype.itemsize * int(np.prod(shape, dtype=object)):
                raise ValueError(f"array {name!r}: {len(data)} bytes do not hold {dtype} {tuple(shape)}")
            # Frombuffer on a bytearray: writable, no copy. Native byte order for the caller.
            array = np.frombuffer(data, dtype=dtype).reshape(shape)
            arrays[name] = array if dtype.isnative else array.astype(dtype.newbyteorder("="))
        listed = header.pop("blobs", [])
        if not isinstance(listed, list):
            raise ValueError(f"'blobs' must be a list of payload indices, got {type(listed).__name__}")
        blobs = [bytes(_payload(payloads, i, "a blob")) for i in listed]
    except (KeyError, TypeError, IndexError, ValueError) as exc:
        raise MalformedMessage(f"malformed array or blob description in a {kind!r} frame: {exc}",
                               request_id=request_id) from None
    return Message(kind, header, arrays, blobs)


# --------------------------------------------------------------------------- reconstructions

_SCENE_FIELDS = GaussianScene.PER_GAUSSIAN  # means, scales, rotations, opacities, sh
_CAMERA_FIELDS = ("c2w", "intrinsics", "image_sizes")  # the wire's names for the Cameras' c2w, K and sizes
_ARRAY_FIELDS = _SCENE_FIELDS + ("view_index",) + _CAMERA_FIELDS + ("predicted_focal", "model_intrinsics")


def reconstruction_to_message(rec: Reconstruction, request_id: Any, include_images: bool = True) -> Message:
    arrays = {name: getattr(rec.scene, name) for name in _SCENE_FIELDS}
    arrays.update(view_index=rec.view_index, c2w=rec.c2w, intrinsics=rec.intrinsics, image_sizes=rec.image_sizes,
                  predicted_focal=rec.predicted_focal, model_intrinsics=rec.model_intrinsics)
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
    arrays = message.arrays
    width, height = message.get("model_size", (0, 0))
    sources = [str(name) for name in message.get("sources", [])]
    try:
        cameras = Cameras(arrays["c2w"], arrays["intrinsics"], arrays["image_sizes"],
                          sources if len(sources) == len(arrays["c2w"]) else [])
        return Reconstruction(
            scene=GaussianScene(**{name: arrays[name] for name in _SCENE_FIELDS}),
            cameras=cameras,
            view_index=arrays["view_index"],
            predicted_focal=arrays["predicted_focal"],
            model_intrinsics=arrays["model_intrinsics"],
            model_size=(int(width), int(height)),
            images=arrays.get("images"),
            poses_given=bool(message.get("poses_given", False)),
            intrinsics_given=bool(message.get("intrinsics_given", False)),
            info=dict(message.get("info") or {}),
        )
    except InputError as exc:
        raise ProtocolError(f"result message: {exc}") from None
