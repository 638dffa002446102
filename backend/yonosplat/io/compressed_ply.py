"""PlayCanvas / SuperSplat compressed PLY (``.compressed.ply``), numpy only.

A PLY with three elements: ``chunk`` (per 256 splats: float bounds of position, log
scale and base colour), ``vertex`` (four uint32 words a splat) and an optional ``sh``
(one uchar per f_rest, in the standard channel-major order). Within its chunk's bounds
a splat stores position and log scale as 11/10/11 bits, its base colour (0.5 + SH_C0 *
f_dc) and opacity as 8 bits each, and its rotation as the index of the largest
quaternion component plus 10 bits for each of the other three. SH rest coefficients are
stored as trunc((f / 8 + 0.5) * 256). Axes are the PLY's (no conversion).

Splats keep their order (the chunks are consecutive runs of 256); SuperSplat sorts them
along a Morton curve first, which tightens the bounds. Either way, the file reads back.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..core.sh import SH_C0
from .atomic import atomic_write
from .checks import read_input_file, require_finite, require_writable_scene
from .parallel import for_row_blocks
from .ply import GaussianScene, check_body_size, parse_ply_header

CHUNK = 256
CHUNK_PROPERTIES = ("min_x", "min_y", "min_z", "max_x", "max_y", "max_z",
                    "min_scale_x", "min_scale_y", "min_scale_z", "max_scale_x", "max_scale_y", "max_scale_z",
                    "min_r", "min_g", "min_b", "max_r", "max_g", "max_b")
VERTEX_PROPERTIES = ("packed_position", "packed_rotation", "packed_scale", "packed_color")
_ROTATION_SCALE = np.sqrt(2.0) * 0.5  # the three smaller components lie in [-1/sqrt2, 1/sqrt2]
# An SH byte's value: the centre of its 1/256 bucket of [-4, 4], with 0 and 255 at the ends.
_SH_BUCKET_CENTRES = ((np.r_[0.0, (np.arange(1, 255) + 0.5) / 256.0, 1.0] - 0.5) * 8.0).astype(np.float32)


def is_compressed_ply(header_text: str) -> bool:
    return "element chunk" in header_text and "packed_position" in header_text


# ---------------------------------------------------------------------------------------- writing

def _chunk_bounds(values: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-chunk min and max of (N, C) values; the last chunk may be partial."""
    chunks = -(-n // CHUNK)
    padded = np.concatenate([values, np.repeat(values[-1:], chunks * CHUNK - n, axis=0)])
    blocks = padded.reshape(chunks, CHUNK, -1)
    return blocks.min(axis=1), blocks.max(axis=1)


def _unit_in_chunk(values, low, high) -> np.ndarray:
    """(values - min) / (max - min) per chunk, 0 for a flat range, clipped to [0, 1]."""
    low, high = (np.repeat(bound, CHUNK, axis=0)[: len(values)] for bound in (low, high))
    span = high - low
    out = np.where(span < 1e-5, 0.0, (values - low) / np.where(span < 1e-5, 1.0, span))
    return np.clip(out, 0.0, 1.0)


def _unorm(values: np.ndarray, bits: int) -> np.ndarray:
    top = (1 << bits) - 1
    return np.clip(np.floor(values * top + 0.5), 0, top).astype(np.uint32)


def _pack_11_10_11(unit: np.ndarray) -> np.ndarray:
    return (_unorm(unit[:, 0], 11) << 21) | (_unorm(unit[:, 1], 10) << 11) | _unorm(unit[:, 2], 11)


def _pack_rotations(quats: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions -> uint32: the largest component's index in the top 2 bits, then
    the other three (sign-normalised so the largest is positive) in 10 bits each."""
    quats = quats / np.maximum(np.linalg.norm(quats, axis=1, keepdims=True), 1e-12)
    largest = np.argmax(np.abs(quats), axis=1)
    quats *= np.where(np.take_along_axis(quats, largest[:, None], 1) < 0, -1.0, 1.0)
    rotation = largest.astype(np.uint32)
    for i in range(4):
        field = _unorm(quats[:, i] * _ROTATION_SCALE + 0.5, 10)
        rotation = np.where(largest != i, (rotation << 10) | field, rotation)
    return rotation


def write_compressed_ply(path: str | os.PathLike, scene: GaussianScene) -> dict:
    """Write ``scene`` as a compressed PLY (atomically); returns what was quantised."""
    require_writable_scene(scene, f"{path}: cannot write")
    n = scene.num_gaussians
    if n == 0:
        raise InputError(f"{path}: there are no Gaussians to write; a compressed PLY needs at least one")
    rest_count = 3 * (scene.sh.shape[1] - 1)
    chunks = np.empty((-(-n // CHUNK), len(CHUNK_PROPERTIES)), dtype="<f4")
    vertex = np.empty((n, len(VERTEX_PROPERTIES)), dtype="<u4")
    sh_bytes = np.empty((n, rest_count), dtype=np.uint8)

    def encode(lo: int, hi: int) -> None:  # lo is a chunk boundary, so blocks hold whole chunks
        rows = hi - lo
        means = np.asarray(scene.means[lo:hi], dtype=np.float64)
        log_scales = np.clip(np.log(np.maximum(np.asarray(scene.scales[lo:hi], dtype=np.float64), 1e-30)), -20.0, 20.0)
        colours = np.asarray(scene.sh[lo:hi, 0], dtype=np.float64) * SH_C0 + 0.5
        bounds = [_chunk_bounds(values, rows) for values in (means, log_scales, colours)]
        colour_unit = _unit_in_chunk(colours, *bounds[2])
        vertex[lo:hi, 0] = _pack_11_10_11(_unit_in_chunk(means, *bounds[0]))
        vertex[lo:hi, 1] = _pack_rotations(np.asarray(scene.rotations[lo:hi], dtype=np.float64))
        vertex[lo:hi, 2] = _pack_11_10_11(_unit_in_chunk(log_scales, *bounds[1]))
        vertex[lo:hi, 3] = ((_unorm(colour_unit[:, 0], 8) << 24) | (_unorm(colour_unit[:, 1], 8) << 16)
                            | (_unorm(colour_unit[:, 2], 8) << 8)
                            | _unorm(np.asarray(scene.opacities[lo:hi], dtype=np.float64), 8))
        chunks[lo // CHUNK: -(-hi // CHUNK)] = np.concatenate([bound for pair in bounds for bound in pair], axis=1)
        if rest_count:  # channel-major, as f_rest is ordered
            rest = np.asarray(scene.sh[lo:hi, 1:], dtype=np.float32).transpose(0, 2, 1).reshape(rows, rest_count)
            scaled = rest * np.float32(256.0 / 8.0) + np.float32(128.0)
            sh_bytes[lo:hi] = np.clip(np.trunc(scaled, out=scaled), 0, 255, out=scaled)

    for_row_blocks(n, encode, multiple=CHUNK)

    header = ["ply", "format binary_little_endian 1.0", "comment written by yonosplat (compressed PLY)",
              f"element chunk {len(chunks)}", *(f"property float {p}" for p in CHUNK_PROPERTIES),
              f"element vertex {n}", *(f"property uint {p}" for p in VERTEX_PROPERTIES)]
    if rest_count:
        header += [f"element sh {n}", *(f"property uchar f_rest_{i}" for i in range(rest_count))]
    header.append("end_header")
    with atomic_write(path, "wb") as handle:
        handle.write(("\n".join(header) + "\n").encode("ascii"))
        for table in (chunks, vertex, sh_bytes):
            if table.size:  # SH degree 0 has no sh element (and memoryview cannot cast an empty 2-D array)
                handle.write(memoryview(table).cast("B"))
    return {"format": "compressed PLY", "quantised": "positions and log scales to 11/10/11 bits within each chunk "
            "of 256, colours and opacities to 8 bits, rotations to 10 bits a component, SH to 8 bits"}


# ---------------------------------------------------------------------------------------- reading

def read_compressed_ply(path: str | os.PathLike, raw: bytes | None = None) -> GaussianScene:
    """Read a compressed PLY (the caller may pass the bytes it already read)."""
    path = Path(path)
    if raw is None:
        raw = read_input_file(path, "a .compressed.ply")
    fmt, elements, body_start = parse_ply_header(path, raw)
    if fmt != "binary_little_endian":
        raise InputError(f"{path}: a compressed PLY must be binary little endian, this one is {fmt}")
    by_name = {name: (count, props) for name, count, props in elements}
    for name, wanted in (("chunk", CHUNK_PROPERTIES[:12]), ("vertex", VERTEX_PROPERTIES)):
        if name not in by_name:
            raise InputError(f"{path}: no '{name}' element; not a compressed PLY")
        missing = [p for p in wanted if p not in [q for q, _ in by_name[name][1]]]
        if missing:
            raise InputError(f"{path}: the '{name}' element lacks {', '.join(missing)}; not a compressed PLY")
    if any(isinstance(t, tuple) for _, _, props in elements for _, t in props):
        raise InputError(f"{path}: an element has list properties; not a compressed PLY")
    check_body_size(path, raw, fmt, elements, body_start)
    tables, offset = {}, body_start
    for name, count, props in elements:
        dtype = np.dtype([(p, "<" + t) for p, t in props])
        if len(raw) - offset < dtype.itemsize * count:
            raise InputError(f"{path}: the file is truncated: element {name!r} promises {count:,} rows "
                             f"({dtype.itemsize * count:,} bytes) but only {len(raw) - offset:,} bytes follow")
        tables[name] = np.frombuffer(raw, dtype=dtype, count=count, offset=offset)
        offset += dtype.itemsize * count
    chunk, vertex = tables["chunk"], tables["vertex"]
    for name in chunk.dtype.names:
        if chunk.dtype[name].kind == "f":
            require_finite(str(path), f"the chunk bound {name}", chunk[name], item="chunk")
    n = len(vertex)
    if len(chunk) != -(-n // CHUNK):
        raise InputError(f"{path}: {len(chunk)} chunks for {n:,} splats; a compressed PLY has one chunk per "
                         f"{CHUNK} splats ({-(-n // CHUNK)} here); the file is corrupt")
    coefficients, sh_table = 1, None
    if "sh" in tables:
        sh_table = tables["sh"]
        count = len(sh_table.dtype.names)
        if count not in (9, 24, 45) or len(sh_table) != n:
            raise InputError(f"{path}: the 'sh' element has {count} properties and {len(sh_table):,} rows; "
                             f"9, 24 or 45 properties and one row per splat ({n:,}) were expected")
        if sh_table.dtype.names != tuple(f"f_rest_{i}" for i in range(count)) or sh_table.dtype.itemsize != count:
            raise InputError(f"{path}: the 'sh' element must hold uchar f_rest_0 .. f_rest_{count - 1} in order")
        coefficients = count // 3 + 1
        sh_table = sh_table.view(np.uint8).reshape(n, count)
    has_colour_bounds = "min_r" in [p for p, _ in by_name["chunk"][1]]
    scene = GaussianScene(means=np.empty((n, 3), np.float32), scales=np.empty((n, 3), np.float32),
                          rotations=np.empty((n, 4), np.float32), opacities=np.empty(n, np.float32),
                          sh=np.empty((n, coefficients, 3), np.float32))

    def decode(lo: int, hi: int) -> None:  # lo is a chunk boundary
        rows = hi - lo
        block, chunk_rows = vertex[lo:hi], chunk[lo // CHUNK: -(-hi // CHUNK)]

        def per_splat(name: str) -> np.ndarray:  # a chunk's value for each of its splats
            return np.repeat(chunk_rows[name].astype(np.float64), CHUNK)[:rows]

        def lerp(prefix: str, packed, out):  # 11/10/11 bits: x at bit 21, y at 11, z at 0
            for column, (axis, width, at) in enumerate(zip("xyz", (11, 10, 11), (21, 11, 0))):
                low, high = per_splat(f"min_{prefix}{axis}"), per_splat(f"max_{prefix}{axis}")
                unit = ((packed >> at) & ((1 << width) - 1)) / float((1 << width) - 1)
                out[:, column] = low + (high - low) * unit
            return out

        lerp("", block["packed_position"].astype(np.uint32), scene.means[lo:hi])
        scene.scales[lo:hi] = np.exp(lerp("scale_", block["packed_scale"].astype(np.uint32), np.empty((rows, 3))))

        rest = block["packed_rotation"].astype(np.uint32)
        largest = rest >> 30
        quats = np.zeros((rows, 4))
        for i in (3, 2, 1, 0):  # the last component written sits in the lowest bits
            take = largest != i
            quats[:, i] = np.where(take, ((rest & 1023) / 1023.0 - 0.5) / _ROTATION_SCALE, 0.0)
            rest = np.where(take, rest >> 10, rest)
        quats[np.arange(rows), largest] = np.sqrt(np.maximum(0.0, 1.0 - np.sum(quats * quats, axis=1)))
        scene.rotations[lo:hi] = quats

        packed = block["packed_color"].astype(np.uint32)
        unit = np.stack([(packed >> shift) & 255 for shift in (24, 16, 8)], axis=1) / 255.0
        if has_colour_bounds:
            low = np.stack([per_splat(f"min_{c}") for c in "rgb"], axis=1)
            high = np.stack([per_splat(f"max_{c}") for c in "rgb"], axis=1)
            unit = low + (high - low) * unit
        scene.opacities[lo:hi] = (packed & 255) / 255.0
        scene.sh[lo:hi, 0] = (unit - 0.5) / SH_C0
        if sh_table is not None:
            values = _SH_BUCKET_CENTRES[sh_table[lo:hi]]
            scene.sh[lo:hi, 1:] = values.reshape(rows, 3, coefficients - 1).transpose(0, 2, 1)

    def decode_quietly(lo: int, hi: int) -> None:  # overflows are reported below, with the file's name
        with np.errstate(over="ignore", invalid="ignore"):
            decode(lo, hi)

    for_row_blocks(n, decode_quietly, multiple=CHUNK)
    for what, values in (("positions", scene.means), ("scales", scene.scales), ("colours", scene.sh)):
        require_finite(str(path), f"{what} (its chunk's bounds overflow)", values, item="splat")
    return scene
