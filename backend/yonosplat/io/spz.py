"""Niantic SPZ Gaussian splat files, numpy only (written from the format description of
nianticlabs/spz; no code taken from it).

Layout: a 16-byte header (magic "NGSP", version, point count, SH degree, fractional
bits, flags, reserved), then, per attribute for all points: positions as 24-bit fixed
point (3 bytes each), alpha (1 byte, activated opacity), colour (3 bytes, the SH DC band
scaled by 0.15), log scales (3 bytes, (s + 10) * 16), rotation and the higher SH bands
(1 byte per coefficient; readers take any byte, a writer chooses how many bits to keep).
Versions 1-3 gzip the whole stream; version 4 has a 32-byte header and a zstd stream per
attribute.
Rotations are the x, y, z of a w >= 0 quaternion in version 2, and "smallest three"
(2 bits for the largest component, 10 bits for each other) from version 3.

SPZ stores right-up-back (RUB) axes; PLY files and this package use right-down-forward
(RDF, OpenCV): both turn y and z around, so positions, rotations and SH flip signs.
This module writes version 3 (gzip: read by every SPZ reader) and reads 2 to 4.
"""

from __future__ import annotations

import os
import struct
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ..errors import InputError
from .atomic import atomic_write
from .checks import read_input_file, require_finite, require_writable_scene
from .parallel import for_row_blocks
from ..core import GaussianScene

SPZ_MAGIC = 0x5053474E  # "NGSP" little endian
WRITE_VERSION = 3
COLOR_SCALE = 0.15
# Bits kept of each SH byte, every band. The reference writer keeps 4 for degrees 2-3,
# which costs a degree-3 scene several dB of render PSNR against the PLY; 5 bits keeps it
# above the 40 dB that tests/test_formats.py asks, for a slightly larger file.
SH_BITS = 5
MAX_FRACTIONAL_BITS = 12  # 1/4096 units; fewer where the scene is too large for 24 bits
_SQRT1_2 = np.float64(np.sqrt(0.5))

# RDF <-> RUB: y and z change sign. For quaternions (x, y, z part) and for each SH
# coefficient, the sign of the basis function under (x, y, z) -> (x, -y, -z).
_FLIP_POSITION = np.array([1.0, -1.0, -1.0])
_SH_OF_BYTE = ((np.arange(256) - 128.0) / 128.0).astype(np.float32)
_COLOUR_OF_BYTE = ((np.arange(256) / 255.0 - 0.5) / COLOR_SCALE).astype(np.float32)
_FLIP_SH = np.array([-1, -1, 1,  # y, z, x
                     -1, 1, 1, -1, 1,  # xy, yz, 3z^2-1, xz, x^2-y^2
                     -1, 1, -1, -1, 1, -1, 1], dtype=np.float64)


def _u8(values: np.ndarray) -> np.ndarray:
    return np.clip(np.round(values), 0, 255).astype(np.uint8)


def _bucket_table(bits: int) -> np.ndarray:
    """Byte -> the centre of its bucket of 2^(8 - bits) values (clamped to 255)."""
    bucket = 1 << (8 - bits)
    return np.minimum((np.arange(256) + bucket // 2) // bucket * bucket, 255).astype(np.uint8)


_SH_BUCKET = _bucket_table(SH_BITS)


def _sh_bytes(rest: np.ndarray) -> np.ndarray:
    """(N, K-1, 3) SH coefficients (PLY axes) -> SPZ bytes: the RUB sign, 8 bits, then the centre
    of a bucket of 2^(8 - SH_BITS) (0 stays exact)."""
    scale = (_FLIP_SH[: rest.shape[1]] * 128.0).astype(np.float32)[:, None]
    scaled = np.multiply(rest, scale, dtype=np.float32)
    np.rint(scaled, out=scaled)
    np.clip(scaled, -128.0, 127.0, out=scaled)
    scaled += 128.0
    return _SH_BUCKET[scaled.astype(np.uint8)]


def _gzip(data: bytes, level: int, block: int = 1 << 23) -> bytes:
    """One gzip member, its blocks deflated on all cores (as pigz does): each block but the
    last ends with a sync flush, so the raw deflate streams join into one valid stream.
    SPZ readers expect exactly one member."""
    pieces = [data[i: i + block] for i in range(0, len(data), block)] or [b""]

    def deflate(index: int) -> bytes:
        compressor = zlib.compressobj(level, zlib.DEFLATED, -15)
        last = index == len(pieces) - 1
        return compressor.compress(pieces[index]) + compressor.flush(zlib.Z_FINISH if last else zlib.Z_SYNC_FLUSH)

    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:  # zlib releases the GIL
        body = b"".join(pool.map(deflate, range(len(pieces))))
    header = b"\x1f\x8b\x08\x00\x00\x00\x00\x00\x00\xff"  # deflate, no name, mtime 0, unknown OS
    return header + body + struct.pack("<II", zlib.crc32(data), len(data) & 0xFFFFFFFF)


def _encode_smallest_three(q: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions in x, y, z, w order -> (N, 4) bytes."""
    largest = np.argmax(np.abs(q), axis=1)
    negate = np.take_along_axis(q, largest[:, None], 1)[:, 0] < 0
    packed = largest.astype(np.uint32)
    for i in range(4):  # the other components, in index order, 10 bits each
        keep = largest != i
        negative = (q[:, i] < 0) ^ negate
        magnitude = np.floor(511.0 * np.abs(q[:, i]) / _SQRT1_2 + 0.5).astype(np.uint32)
        field = (negative.astype(np.uint32) << 9) | np.minimum(magnitude, 511)
        packed = np.where(keep, (packed << 10) | field, packed)
    return packed.astype("<u4").view(np.uint8).reshape(-1, 4)


def _decode_smallest_three(raw: np.ndarray) -> np.ndarray:
    packed = raw.reshape(-1, 4).copy().view("<u4")[:, 0].astype(np.uint32)
    largest = packed >> 30
    q = np.zeros((len(packed), 4))
    rest = packed.copy()
    for i in (3, 2, 1, 0):  # the last component written sits in the lowest bits
        take = largest != i
        value = _SQRT1_2 * (rest & 511) / 511.0
        value = np.where((rest >> 9) & 1, -value, value)
        q[:, i] = np.where(take, value, 0.0)
        rest = np.where(take, rest >> 10, rest)
    missing = np.sqrt(np.maximum(0.0, 1.0 - np.sum(q * q, axis=1)))
    q[np.arange(len(q)), largest] = missing
    return q


def write_spz(path: str | os.PathLike, scene: GaussianScene, compression_level: int = 1) -> dict:
    """Write ``scene`` as SPZ version 3 (atomically); returns what was quantised, for messages.

    gzip level 1 by default: the quantised bytes compress to within about 10 % of level 6
    in a fraction of the time."""
    require_writable_scene(scene, f"{path}: cannot write")
    path = Path(path)
    n = scene.num_gaussians
    degree = scene.sh_degree
    means = np.asarray(scene.means, dtype=np.float64) * _FLIP_POSITION
    extent = float(np.abs(means).max()) if n else 0.0  # the RUB positions are read block by block below
    fractional_bits = MAX_FRACTIONAL_BITS
    while fractional_bits > 0 and extent * (1 << fractional_bits) >= (1 << 23) - 1:
        fractional_bits -= 1
    if extent * (1 << fractional_bits) >= (1 << 23) - 1:
        raise InputError(f"{path}: a position reaches {extent:g}, beyond what SPZ's 24-bit fixed point holds "
                         f"({(1 << 23) - 1:,} units); scale the scene down first")
    header = struct.pack("<IIIBBBB", SPZ_MAGIC, WRITE_VERSION, n, degree, fractional_bits, 0, 0)
    stream = np.empty(len(header) + sum(_stream_sizes(n, degree, 4)), dtype=np.uint8)
    stream[: len(header)] = np.frombuffer(header, dtype=np.uint8)
    positions, alphas, colors, scales, rotations, sh = _stream_views(stream[len(header):], n, degree, 4)

    def encode(lo: int, hi: int) -> None:
        fixed = np.round(means[lo:hi] * (1 << fractional_bits)).astype("<i4") & 0xFFFFFF
        positions[lo:hi] = fixed.view(np.uint8).reshape(hi - lo, 3, 4)[:, :, :3].reshape(hi - lo, 9)
        alphas[lo:hi, 0] = _u8(np.asarray(scene.opacities[lo:hi], dtype=np.float64) * 255.0)
        colors[lo:hi] = _u8(np.asarray(scene.sh[lo:hi, 0], dtype=np.float64) * (COLOR_SCALE * 255.0) + 127.5)
        log_scales = np.log(np.maximum(np.asarray(scene.scales[lo:hi], dtype=np.float64), 1e-30))
        scales[lo:hi] = _u8((log_scales + 10.0) * 16.0)
        w, x, y, z = np.asarray(scene.rotations[lo:hi], dtype=np.float64).T
        xyzw = np.stack([x, -y, -z, w], axis=1)  # RDF -> RUB
        xyzw /= np.maximum(np.linalg.norm(xyzw, axis=1, keepdims=True), 1e-12)
        rotations[lo:hi] = _encode_smallest_three(xyzw)
        sh[lo:hi] = _sh_bytes(scene.sh[lo:hi, 1:]).reshape(hi - lo, -1)

    for_row_blocks(n, encode)
    with atomic_write(path, "wb") as handle:
        handle.write(_gzip(memoryview(stream), compression_level))
    return {"format": "spz", "quantised": f"positions to 1/{1 << fractional_bits}, colours and opacities to "
            f"8 bits, log scales to 1/16, rotations to 10 bits a component, SH to {SH_BITS} bits"}


def read_spz(path: str | os.PathLike) -> GaussianScene:
    """Read an SPZ file (versions 2 and 3 with gzip, 4 with zstd) into a GaussianScene (PLY axes)."""
    path = Path(path)
    raw = read_input_file(path, "an .spz file")
    if raw[:4] == b"NGSP":
        return _read_v4(path, raw)
    inflater = _Inflater(path, raw)
    data = inflater.read(16)
    if len(data) < 16:
        raise InputError(f"{path}: the SPZ stream is only {len(data)} bytes; the file is truncated")
    magic, version, n, degree, fractional_bits, flags, _ = struct.unpack("<IIIBBBB", data[:16])
    _check_header(path, magic, version, degree, (2, 3))
    rotation_bytes = 4 if version >= 3 else 3
    sizes = _stream_sizes(n, degree, rotation_bytes)
    needed = 16 + sum(sizes)
    _check_count(path, n, needed, len(raw), DEFLATE_MAX_RATIO)
    data += inflater.read(needed - 16)  # never more than the header's splats need
    if len(data) < needed:
        raise InputError(f"{path}: the header promises {n:,} splats ({needed:,} bytes) but the data holds "
                         f"{len(data):,}; the file is truncated or its count is wrong")
    if inflater.read(1):
        raise InputError(f"{path}: the data goes on past the header's {n:,} splats; its count is wrong or the "
                         f"file is corrupt")
    streams, offset = [], 16
    for size in sizes:
        streams.append(np.frombuffer(data, dtype=np.uint8, count=size, offset=offset))
        offset += size
    return _scene_from_streams(path, n, degree, fractional_bits, rotation_bytes, streams)


# Deflate cannot shrink data by more than about 1032:1, zstd by more than about 32768:1
# (its largest blocks of one repeated byte), so a header whose count needs more bytes than
# its file can hold lies, and is refused before anything is decompressed.
DEFLATE_MAX_RATIO = 1100
ZSTD_MAX_RATIO = 40000
MAX_SPLATS = 1 << 26  # far beyond real scenes (tens of millions); bounds what a bomb can allocate


def _check_count(path, n: int, needed: int, file_size: int, max_ratio: int) -> None:
    if n > MAX_SPLATS or needed > file_size * max_ratio:
        raise InputError(f"{path}: the header claims {n:,} splats ({needed:,} bytes), more than a file of "
                         f"{file_size:,} bytes can hold (or than this reader takes, {MAX_SPLATS:,}); the file is "
                         f"corrupt")


class _Inflater:
    """The gzip members of an SPZ file, inflated a bounded piece at a time."""

    def __init__(self, path, raw: bytes):
        self.path, self.rest = path, raw
        self.inflater = zlib.decompressobj(wbits=31)

    def read(self, size: int) -> bytes:
        """Up to ``size`` more bytes of the decompressed stream (fewer at its end)."""
        pieces, wanted = [], size
        try:
            while wanted > 0:
                if self.inflater.eof:  # a member ended; another may follow (concatenated gzip is valid)
                    self.rest = self.inflater.unused_data
                    if not self.rest:
                        break
                    self.inflater = zlib.decompressobj(wbits=31)
                before = len(self.rest)
                piece = self.inflater.decompress(self.rest, wanted)
                self.rest = self.inflater.unconsumed_tail
                if not piece and not self.inflater.eof and len(self.rest) == before:
                    raise InputError(f"{self.path}: the gzip stream ends early; the file is truncated")
                pieces.append(piece)
                wanted -= len(piece)
        except zlib.error as exc:
            raise InputError(f"{self.path}: not an SPZ file (neither gzip nor an 'NGSP' header: {exc}); pass a "
                             f"real .spz file or re-export it") from None
        return b"".join(pieces)


def _check_header(path, magic, version, degree, versions) -> None:
    if magic != SPZ_MAGIC:
        raise InputError(f"{path}: wrong magic number {magic:#010x} (SPZ files start with 'NGSP'); not an SPZ file")
    if version not in versions:
        raise InputError(f"{path}: SPZ version {version} is not supported (this reader knows 2, 3 and 4)")
    if degree > 3:
        raise InputError(f"{path}: SH degree {degree} in the header; SPZ holds degrees 0 to 3")


def _bytes_per_splat(degree: int, rotation_bytes: int) -> list[int]:
    """Positions, alpha, colour, scales, rotation, SH: each stream's bytes per splat."""
    return [9, 1, 3, 3, rotation_bytes, ((degree + 1) ** 2 - 1) * 3]


def _stream_sizes(n: int, degree: int, rotation_bytes: int) -> list[int]:
    return [n * width for width in _bytes_per_splat(degree, rotation_bytes)]


def _stream_views(data: np.ndarray, n: int, degree: int, rotation_bytes: int) -> list[np.ndarray]:
    """The attribute streams laid end to end in ``data``, each (n, bytes per splat)."""
    views, offset = [], 0
    for width in _bytes_per_splat(degree, rotation_bytes):
        views.append(data[offset: offset + n * width].reshape(n, width))
        offset += n * width
    return views


def _read_v4(path: Path, raw: bytes) -> GaussianScene:
    if len(raw) < 32:
        raise InputError(f"{path}: the SPZ header is cut short ({len(raw)} bytes); the file is truncated")
    magic, version, n, degree, fractional_bits, flags, num_streams, toc = struct.unpack("<IIIBBBBI", raw[:20])
    _check_header(path, magic, version, degree, (4,))
    sizes = [s for s in _stream_sizes(n, degree, 4) if s]
    _check_count(path, n, sum(sizes), len(raw), ZSTD_MAX_RATIO)
    if num_streams != len(sizes) or toc < 32 or toc + 16 * num_streams > len(raw):
        raise InputError(f"{path}: the SPZ stream table does not match {n:,} splats of SH degree {degree}; "
                         f"the file is corrupt")
    try:
        import zstandard
    except ImportError:
        raise InputError(f"{path}: this SPZ is version 4 (zstd streams); reading it needs the 'zstandard' "
                         f"package (pip install zstandard)") from None
    decompressor = zstandard.ZstdDecompressor()
    streams, offset = [], toc + 16 * num_streams
    for index, expected in enumerate(sizes):  # the non-empty streams, in order
        compressed, uncompressed = struct.unpack_from("<QQ", raw, toc + 16 * index)
        if uncompressed != expected or offset + compressed > len(raw):
            raise InputError(f"{path}: SPZ stream {index} does not match the header's {n:,} splats; the file is "
                             f"truncated or corrupt")
        try:
            data = decompressor.decompress(raw[offset: offset + compressed], max_output_size=expected)
        except zstandard.ZstdError as exc:
            raise InputError(f"{path}: SPZ stream {index} cannot be decompressed ({exc}); the file is corrupt") \
                from None
        if len(data) != expected:
            raise InputError(f"{path}: SPZ stream {index} holds {len(data):,} bytes, {expected:,} expected")
        streams.append(np.frombuffer(data, dtype=np.uint8))
        offset += compressed
    # An empty stream (SH at degree 0, everything when there are no splats) has no entry.
    filled = iter(streams)
    streams = [next(filled) if size else np.zeros(0, dtype=np.uint8) for size in _stream_sizes(n, degree, 4)]
    return _scene_from_streams(path, n, degree, fractional_bits, 4, streams)


def _scene_from_streams(path, n, degree, fractional_bits, rotation_bytes, streams) -> GaussianScene:
    positions, alphas, colors, scales, rotations, sh = (
        stream.reshape(n, width) for stream, width in zip(streams, _bytes_per_splat(degree, rotation_bytes)))
    coefficients = (degree + 1) ** 2
    # One gather through a table per coefficient (the colour's for band 0; the SH bytes'
    # with the coefficient's RUB -> RDF sign after it) fills the whole (N, K, 3) array.
    tables = np.concatenate([_COLOUR_OF_BYTE[None], _FLIP_SH[: coefficients - 1, None].astype(np.float32)
                             * _SH_OF_BYTE[None]]).ravel()
    table_offsets = (np.arange(coefficients, dtype=np.uint16) * 256)[None, :, None]
    scene = GaussianScene(means=np.empty((n, 3), np.float32), scales=np.empty((n, 3), np.float32),
                          rotations=np.empty((n, 4), np.float32), opacities=np.empty(n, np.float32),
                          sh=np.empty((n, coefficients, 3), np.float32))

    def decode(lo: int, hi: int) -> None:
        rows = hi - lo
        triples = np.zeros((rows * 3, 4), dtype=np.uint8)
        triples[:, :3] = positions[lo:hi].reshape(rows * 3, 3)
        fixed = triples.view("<i4")[:, 0]
        fixed = np.where(fixed & 0x800000, fixed - (1 << 24), fixed)  # sign extension of 24 bits
        scene.means[lo:hi] = fixed.reshape(rows, 3) / float(1 << fractional_bits) * _FLIP_POSITION
        if rotation_bytes == 4:
            xyzw = _decode_smallest_three(rotations[lo:hi])
        else:
            xyz = rotations[lo:hi] / 127.5 - 1.0
            xyzw = np.concatenate([xyz, np.sqrt(np.maximum(0.0, 1.0 - np.sum(xyz * xyz, axis=1)))[:, None]], axis=1)
        x, y, z, w = xyzw.T
        quats = np.stack([w, x, -y, -z], axis=1)  # RUB -> RDF
        scene.rotations[lo:hi] = quats / np.maximum(np.linalg.norm(quats, axis=1, keepdims=True), 1e-12)
        scene.scales[lo:hi] = np.exp(scales[lo:hi] / 16.0 - 10.0)
        scene.opacities[lo:hi] = alphas[lo:hi, 0] / 255.0
        index = np.empty((rows, coefficients, 3), dtype=np.uint16)
        index[:, 0] = colors[lo:hi]
        index[:, 1:] = sh[lo:hi].reshape(rows, coefficients - 1, 3)
        index += table_offsets
        np.take(tables, index, out=scene.sh[lo:hi], mode="clip")  # indices are in range by construction

    for_row_blocks(n, decode)
    require_finite(str(path), "positions", scene.means, item="splat")
    return scene
