"""Gaussian splat PLY files in the standard 3DGS layout (graphdeco-inria), numpy only.

Layout written (all float32, binary little endian):
    x y z  nx ny nz  f_dc_0..2  f_rest_0..(3*(K-1)-1)  opacity  scale_0..2  rot_0..3
with opacity stored as a logit, scales as natural logs, rot as a unit wxyz quaternion
of the Gaussian's *world-frame* orientation, f_rest channel-major (index c*(K-1)+k),
normals zero. Viewers (SuperSplat, gsplat, nerfstudio, the 3DGS SIBR viewer) read it.

The reader also takes ASCII and big-endian files, header comments, extra properties
(returned in ``GaussianScene.extra``) and any property order.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..core import GaussianScene
from ..core.geometry import covariance_to_scale_rotation
from ..core.sh import rgb_to_sh
from .atomic import atomic_write
from .checks import map_input_file, require_finite, require_writable_scene

_REST_COUNTS = {0: 0, 9: 1, 24: 2, 45: 3}  # number of f_rest properties -> SH degree
_HEADER_LIMIT = 1 << 20  # no real header is anywhere near 1 MiB
_HARMLESS_TAIL = 16  # bytes of whitespace after the body; a Gaussian's row is at least 56
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
# Properties this module interprets; everything else in a vertex goes to ``extra``.
_NORMALS = ("nx", "ny", "nz")


# ----------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------

def write_ply(path: str | os.PathLike, scene: GaussianScene | None = None, *, means=None, scales=None,
              rotations=None, covariances=None, opacities=None, sh=None, extra: dict[str, np.ndarray] | None = None) -> Path:
    """Write Gaussians as a binary 3DGS PLY (atomically) and return the path.

    ``scene``: a `GaussianScene` (a `Reconstruction`'s ``.scene``). Or pass arrays: means (N,3),
    opacities (N,) in [0,1], sh (N,K,3) (or (N,3) base colours in [0,1]), and either
    scales (N,3) + rotations (N,4) wxyz in the world frame, or covariances (N,3,3), which
    are eigen-decomposed into scales and rotations.
    """
    if scene is not None:
        if not isinstance(scene, GaussianScene):
            hint = "; pass its .scene" if hasattr(scene, "scene") else ""
            raise InputError(f"write_ply({path}): expected a GaussianScene, got {type(scene).__name__}{hint}")
        scene = scene.to_numpy()
        require_writable_scene(scene, f"{path}: cannot write")
        means, scales, rotations, opacities, sh = scene.means, scene.scales, scene.rotations, scene.opacities, scene.sh
        extra = dict(scene.extra) if extra is None else extra
    table = _vertex_table(path, means, scales, rotations, covariances, opacities, sh, extra or {},
                          checked=scene is not None)
    header = ["ply", "format binary_little_endian 1.0", "comment written by yonosplat (3DGS layout, world-frame rotations)",
              f"element vertex {len(table)}"]
    for name in table.dtype.names:
        header.append(f"property {_type_name(table.dtype[name])} {name}")
    header.append("end_header")
    with atomic_write(path, "wb") as handle:
        handle.write(("\n".join(header) + "\n").encode("ascii"))
        handle.write(memoryview(table).cast("B"))  # the array's own bytes: no second copy of the body
    return Path(path)


def _vertex_table(path, means, scales, rotations, covariances, opacities, sh, extra, checked=False) -> np.ndarray:
    """The vertex rows; ``checked``: require_writable_scene has already found every value finite."""
    def fail(msg: str):
        raise InputError(f"write_ply({path}): {msg}")

    if means is None or opacities is None or sh is None:
        fail("means, opacities and sh are required")
    means = np.asarray(means, dtype=np.float32)
    if means.ndim != 2 or means.shape[1] != 3:
        fail(f"means must be (N, 3), got {means.shape}")
    n = means.shape[0]
    opacities = np.asarray(opacities, dtype=np.float64).reshape(-1)
    sh = np.asarray(sh, dtype=np.float32)
    if sh.ndim == 2 and sh.shape == (n, 3):  # plain colours in [0, 1]
        sh = rgb_to_sh(sh)[:, None, :]
    if sh.ndim != 3 or sh.shape[0] != n or sh.shape[2] != 3 or sh.shape[1] not in (1, 4, 9, 16):
        fail(f"sh must be (N, K, 3) with K in 1, 4, 9, 16, got {sh.shape}")
    if opacities.shape != (n,):
        fail(f"opacities must be ({n},), got {opacities.shape}")
    if covariances is not None:
        covariances = np.asarray(covariances, dtype=np.float64)
        if covariances.shape != (n, 3, 3):
            fail(f"covariances must be ({n}, 3, 3), got {covariances.shape}")
        if not np.isfinite(covariances).all():
            fail("covariances contain NaN or infinite values")
        scales, rotations = covariance_to_scale_rotation(covariances)
    elif scales is None or rotations is None:
        fail("pass covariances, or both scales and rotations")
    scales = np.asarray(scales, dtype=np.float64)
    rotations = np.asarray(rotations, dtype=np.float64)
    if scales.shape != (n, 3) or rotations.shape != (n, 4):
        fail(f"scales must be ({n}, 3) and rotations ({n}, 4), got {scales.shape} and {rotations.shape}")
    for name, arr in (("means", means), ("scales", scales), ("rotations", rotations), ("opacities", opacities),
                      ("sh", sh)):
        if not checked and not np.isfinite(arr).all():
            fail(f"{name} contains NaN or infinite values")
    rotations = _unit_quaternions(rotations)
    # Clamp so that fully transparent/opaque and zero-size Gaussians stay finite on disk.
    eps = 1e-7
    clipped = np.clip(opacities, eps, 1 - eps)
    logits = np.log(clipped) - np.log1p(-clipped)
    log_scales = np.log(np.maximum(scales, 1e-30))

    num_rest = 3 * (sh.shape[1] - 1)
    names = ["x", "y", "z", *_NORMALS, "f_dc_0", "f_dc_1", "f_dc_2", *(f"f_rest_{i}" for i in range(num_rest)),
             "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    matrix = np.empty((n, len(names)), dtype="<f4")
    matrix[:, 0:3] = means
    matrix[:, 3:6] = 0.0
    matrix[:, 6:9] = sh[:, 0, :]
    matrix[:, 9:9 + num_rest] = sh[:, 1:, :].transpose(0, 2, 1).reshape(n, num_rest)  # channel-major
    col = 9 + num_rest
    matrix[:, col] = logits
    matrix[:, col + 1:col + 4] = log_scales
    matrix[:, col + 4:col + 8] = rotations
    dtype = np.dtype([(name, "<f4") for name in names])
    table = matrix.view(dtype).reshape(n)
    if not extra:
        return table
    extra_columns = []
    for name, values in extra.items():
        values = np.asarray(values)
        if name in names or not name.isidentifier() or values.shape != (n,) or values.dtype.kind not in "iuf":
            fail(f"extra property {name!r} must be a new name with ({n},) numbers, got {values.shape} {values.dtype}")
        extra_columns.append((name, values))
    full = np.empty(n, dtype=np.dtype(dtype.descr + [(name, v.dtype.newbyteorder("<")) for name, v in extra_columns]))
    for name in names:
        full[name] = table[name]
    for name, values in extra_columns:
        full[name] = values
    return full


def _unit_quaternions(quats: np.ndarray) -> np.ndarray:
    """Normalise quaternions; ones already unit to float32 precision are left untouched so
    that write -> read -> write round trips are bit exact. Zero quaternions become identity."""
    norm = np.linalg.norm(quats, axis=1, keepdims=True)
    needs = np.abs(norm - 1) > 1e-6
    if not needs.any():  # all unit already (zero ones are not): nothing to change
        return quats
    out = np.where(needs, quats / np.where(norm > 0, norm, 1), quats)
    return np.where(norm > 0, out, np.array([1.0, 0.0, 0.0, 0.0]))


def _type_name(dtype: np.dtype) -> str:
    names = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
             "f4": "float", "f8": "double"}
    key = f"{dtype.kind}{dtype.itemsize}"
    if key not in names:
        raise InputError(f"PLY cannot store values of type {dtype}")
    return names[key]


# ----------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------

def read_ply(path: str | os.PathLike, max_sh_degree: int | None = None) -> GaussianScene:
    """Read a 3DGS Gaussian PLY (binary little/big endian or ASCII).

    ``max_sh_degree``: read the SH bands up to this degree only (the others are not
    converted at all; `yonosplat filter` passes its --filter-harmonics degree).

    Raises InputError naming the file when it is not a PLY, is truncated, or lacks the
    Gaussian properties (x y z f_dc_0..2 opacity scale_0..2 rot_0..3).
    """
    path = Path(path)
    raw = map_input_file(path, "a Gaussian splat .ply")  # mapped: the vertex rows are read in place
    fmt, elements, body_start = parse_ply_header(path, raw)
    if any(name == "vertex" and any(p == "packed_position" for p, _ in props) for name, _, props in elements):
        from .compressed_ply import read_compressed_ply  # a compressed PLY behind a plain .ply name

        return read_compressed_ply(path, raw[:])  # its bytes
    check_body_size(path, raw, fmt, elements, body_start)
    vertex = _read_vertex_element(path, raw, fmt, elements, body_start)
    return _to_scene(path, vertex, max_sh_degree)


ROW_KEY = "_yonosplat_row"  # an extra column: each splat's row in the file read_ply_rows read


def read_ply_rows(path: str | os.PathLike, max_sh_degree: int | None = None):
    """(scene, rows) for a plain PLY: binary little-endian, one element (the vertices), every
    property a float32, as 3DGS tools and we write it. ``scene`` is read_ply's, with each
    splat's row number in ``scene.extra[ROW_KEY]``; ``rows`` is the file's own vertex table,
    (names, (N, P) float32 rows), for write_ply_rows. Any other PLY gives (read_ply's scene,
    None)."""
    path = Path(path)
    raw = map_input_file(path, "a Gaussian splat .ply")
    fmt, elements, body_start = parse_ply_header(path, raw)
    plain = fmt == "binary_little_endian" and len(elements) == 1 and elements[0][0] == "vertex" and \
        all(t == "f4" for _, t in elements[0][2])
    if not plain:
        return read_ply(path, max_sh_degree), None
    check_body_size(path, raw, fmt, elements, body_start)
    vertex = _read_vertex_element(path, raw, fmt, elements, body_start)
    scene = _to_scene(path, vertex, max_sh_degree)
    scene.extra[ROW_KEY] = np.arange(len(vertex))
    names = list(vertex.dtype.names)
    return scene, (names, vertex.view(np.float32).reshape(len(vertex), len(names)))


def write_ply_rows(path: str | os.PathLike, rows, kept: np.ndarray | None, sh_degree: int) -> Path:
    """Write rows ``kept`` (None: all) of a file's own vertex table (read_ply_rows' ``rows``)
    as they are, with the SH bands above ``sh_degree`` left out: the values of the splats a
    filter keeps are the file's, byte for byte, and no row is converted."""
    names, table = rows
    rest = [name for name in names if name.startswith("f_rest_")]
    in_file = len(rest) // 3
    per_channel = (sh_degree + 1) ** 2 - 1
    columns, header_names = list(range(len(names))), list(names)
    if per_channel < in_file:  # the bands above sh_degree go; the kept f_rest are numbered anew (channel-major)
        renamed = {f"f_rest_{c * in_file + k}": f"f_rest_{c * per_channel + k}" for c in range(3)
                   for k in range(per_channel)}
        columns = [i for i, name in enumerate(names) if not name.startswith("f_rest_") or name in renamed]
        header_names = [renamed.get(names[i], names[i]) for i in columns]
    count = len(table) if kept is None else len(kept)
    header = ["ply", "format binary_little_endian 1.0", "comment written by yonosplat filter (the kept rows as read)",
              f"element vertex {count}", *(f"property float {name}" for name in header_names), "end_header"]
    with atomic_write(path, "wb") as handle:
        handle.write(("\n".join(header) + "\n").encode("ascii"))
        if kept is None and len(columns) == len(names):
            handle.write(memoryview(np.ascontiguousarray(table)).cast("B"))  # the file's rows: no copy
            return Path(path)
        every = None if len(columns) == len(names) else np.asarray(columns)
        for start in range(0, count, _ROWS_A_BLOCK):  # a block at a time: one block's memory, reused
            picked = slice(start, start + _ROWS_A_BLOCK) if kept is None else kept[start:start + _ROWS_A_BLOCK]
            block = table[picked] if every is None else table[picked][:, every]
            handle.write(memoryview(np.ascontiguousarray(block)).cast("B"))
    return Path(path)


_ROWS_A_BLOCK = 1 << 16


def parse_ply_header(path: Path, raw: bytes):
    """(format, [[element, count, [(property, type)]]], offset of the body), or InputError naming the file."""
    if raw[:3] != b"ply":  # (raw may be an mmap, which has no startswith)
        raise InputError(f"{path}: not a PLY file (it does not start with 'ply'); pass a Gaussian splat .ply")
    end = raw.find(b"end_header", 0, _HEADER_LIMIT)
    if end < 0:
        raise InputError(f"{path}: PLY header has no 'end_header' (file truncated or corrupt)")
    newline = raw.find(b"\n", end)
    body_start = len(raw) if newline < 0 else newline + 1
    lines = raw[:end].decode("latin-1").replace("\r", "").split("\n")
    fmt, elements = None, []  # elements: [name, count, [(prop, type) or (prop, ("list", count_t, item_t))]]
    for number, line in enumerate(lines[1:], start=2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                count = int(words[2])
                if count < 0:
                    raise InputError(f"{path}: PLY header line {number} gives element {words[1]!r} a negative "
                                     f"count ({count}); the file is corrupt")
                elements.append([words[1], count, []])
            elif words[0] == "property" and words[1] == "list":
                elements[-1][2].append((words[4], ("list", _PLY_TYPES[words[2]], _PLY_TYPES[words[3]])))
            elif words[0] == "property":
                elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise ValueError(line)
        except InputError:
            raise
        except (IndexError, KeyError, ValueError):
            raise InputError(f"{path}: PLY header line {number} is malformed: {line.strip()!r}") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"{path}: unsupported PLY format {fmt!r} (expected ascii or binary_little/big_endian)")
    for name, count, props in elements:
        names = [p for p, _ in props]
        if len(set(names)) != len(names):
            raise InputError(f"{path}: element {name!r} names a property twice; the header is corrupt")
        if count and not props:
            raise InputError(f"{path}: element {name!r} has {count} rows but no properties; the header is corrupt")
    return fmt, elements, body_start


def check_body_size(path: Path, raw: bytes, fmt: str, elements, body_start: int) -> None:
    """InputError unless the body holds exactly the rows the header counts: a count that is
    too small would silently drop data, one too large reads past the end."""
    if fmt == "ascii":
        rows = sum(1 for line in raw[body_start:].splitlines() if line.strip())
        promised = sum(count for _, count, _ in elements)
        unit = "lines"
    elif any(isinstance(t, tuple) for _, _, props in elements for _, t in props):
        return  # list properties (a mesh's faces): their size is only known by reading them
    else:
        promised = sum(count * np.dtype([(p, t) for p, t in props]).itemsize for _, count, props in elements)
        tail = raw[body_start + promised:]
        # A stray newline or padding shorter than any Gaussian's row is harmless; more is data the count misses.
        harmless = len(tail) <= _HARMLESS_TAIL and not tail.strip(b" \t\r\n\0")
        rows = promised if harmless else len(raw) - body_start
        unit = "bytes"
    if rows != promised:
        counts = ", ".join(f"{count:,} {name}" for name, count, _ in elements)
        cause = "truncated" if rows < promised else "longer than its header says"
        raise InputError(f"{path}: the header promises {counts} rows ({promised:,} {unit}) but the body holds "
                         f"{rows:,} {unit}: the file is {cause} (a wrong count, or a cut or joined file)")


def _read_vertex_element(path: Path, raw: bytes, fmt: str, elements, body_start: int) -> np.ndarray:
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise InputError(f"{path}: PLY has no 'vertex' element, so it holds no Gaussians")
    if fmt == "ascii":
        return _read_ascii_vertices(path, raw[body_start:], elements)
    order = "<" if fmt == "binary_little_endian" else ">"
    offset = body_start
    for name, count, props in elements:
        if any(isinstance(t, tuple) for _, t in props):
            if name == "vertex":
                raise InputError(f"{path}: vertex element has list properties; not a Gaussian splat PLY")
            raise InputError(f"{path}: element {name!r} before the vertices has list properties (unsupported)")
        dtype = np.dtype([(p, order + t) for p, t in props])
        size = dtype.itemsize * count
        if name == "vertex":
            if len(raw) - offset < size:
                raise InputError(f"{path}: file is truncated: the header promises {count} vertices "
                                 f"({size} bytes) but only {len(raw) - offset} bytes follow")
            return np.frombuffer(raw, dtype=dtype, count=count, offset=offset)
        offset += size
    raise AssertionError("unreachable")


def _read_ascii_vertices(path: Path, body: bytes, elements) -> np.ndarray:
    lines = body.decode("latin-1").splitlines()
    skip = 0
    for name, count, props in elements:
        if name == "vertex":
            if any(isinstance(t, tuple) for _, t in props):
                raise InputError(f"{path}: vertex element has list properties; not a Gaussian splat PLY")
            rows = lines[skip: skip + count]
            try:
                values = np.array(" ".join(rows).split(), dtype=np.float64)
            except ValueError:
                raise InputError(f"{path}: ASCII vertex data contains a non-number") from None
            if len(rows) < count or values.size != count * len(props):
                raise InputError(f"{path}: file is truncated or malformed: expected {count} vertex lines of "
                                 f"{len(props)} numbers")
            table = np.empty(count, dtype=[(p, t) for p, t in props])
            matrix = values.reshape(count, len(props))
            for i, (p, _) in enumerate(props):
                table[p] = matrix[:, i]
            return table
        skip += count
    raise AssertionError("unreachable")


def _column_reader(vertex: np.ndarray):
    """A function giving (N, len(props)) arrays of the named properties.

    When every property is a native float32 (files written by 3DGS tools and by us) the
    records are viewed as one float32 matrix and columns are sliced out of it; otherwise
    each property is read from the structured array.
    """
    dtype = vertex.dtype
    homogeneous = all(dtype[p] == np.dtype("=f4") for p in dtype.names) and dtype.itemsize == 4 * len(dtype.names)
    if homogeneous:
        matrix = vertex.view(np.float32).reshape(len(vertex), len(dtype.names))
        index = {p: i for i, p in enumerate(dtype.names)}

        def stack(props, out_dtype=np.float64):
            cols = [index[p] for p in props]
            start = cols[0]
            if cols == list(range(start, start + len(cols))):  # contiguous block: one slice, a view for float32
                return matrix[:, start:start + len(cols)].astype(out_dtype, copy=False)
            return matrix[:, cols].astype(out_dtype)

        return stack

    def stack(props, out_dtype=np.float64):
        with np.errstate(invalid="ignore", over="ignore"):  # non-finite values are named after the read
            return np.stack([vertex[p].astype(out_dtype) for p in props], axis=1)

    return stack


def _to_scene(path: Path, vertex: np.ndarray, max_sh_degree: int | None = None) -> GaussianScene:
    names = set(vertex.dtype.names)
    required = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
                "rot_0", "rot_1", "rot_2", "rot_3"]
    missing = [p for p in required if p not in names]
    if missing:
        raise InputError(f"{path}: not a Gaussian splat PLY: missing vertex properties {', '.join(missing)} "
                         "(a point cloud or mesh PLY cannot be used; export Gaussians in the 3DGS layout)")
    rest_names = sorted((p for p in names if p.startswith("f_rest_")), key=lambda p: int(p[7:]) if p[7:].isdigit() else -1)
    if len(rest_names) not in _REST_COUNTS or rest_names != [f"f_rest_{i}" for i in range(len(rest_names))]:
        raise InputError(f"{path}: {len(rest_names)} f_rest properties; 3DGS files have 0, 9, 24 or 45 "
                         "(SH degree 0 to 3) numbered from f_rest_0")

    stack = _column_reader(vertex)

    n = len(vertex)
    degree = _REST_COUNTS[len(rest_names)]
    in_file = (degree + 1) ** 2 - 1  # coefficients a channel in the file
    if max_sh_degree is not None and 0 <= max_sh_degree < degree:
        degree = max_sh_degree
    rest_per_channel = (degree + 1) ** 2 - 1
    if rest_per_channel < in_file:  # channel-major: each channel's first coefficients
        rest_names = [f"f_rest_{c * in_file + k}" for c in range(3) for k in range(rest_per_channel)]
    sh = np.empty((n, rest_per_channel + 1, 3), dtype=np.float32)
    sh[:, 0, :] = stack(["f_dc_0", "f_dc_1", "f_dc_2"], np.float32)
    if rest_per_channel:
        sh[:, 1:, :] = stack(rest_names, np.float32).reshape(n, 3, rest_per_channel).transpose(0, 2, 1)
    means = np.array(stack(["x", "y", "z"], np.float32))  # its own, writable array: not a view of the file
    log_scales = stack(["scale_0", "scale_1", "scale_2"])
    raw_rotations = stack(["rot_0", "rot_1", "rot_2", "rot_3"])
    logits = stack(["opacity"])[:, 0]
    for what, values in (("x y z", means), ("scale_*", log_scales), ("rot_*", raw_rotations), ("opacity", logits),
                         ("f_dc_* / f_rest_*", sh)):
        require_finite(str(path), what, values, item="vertex")
    with np.errstate(over="ignore"):  # overflow is reported below, not warned about
        scales = np.exp(log_scales).astype(np.float32)
        opacities = (1.0 / (1.0 + np.exp(-logits))).astype(np.float32)  # exp(+inf) -> opacity 0: fine
    huge = np.flatnonzero(~np.isfinite(scales).all(axis=1))
    if huge.size:
        raise InputError(f"{path}: {huge.size:,} Gaussian(s) have a log scale too large for float32 (exp overflows), "
                         f"the first at vertex {int(huge[0])} (scale {log_scales[huge[0]].max():g}); scale_* must be "
                         f"natural logs of standard deviations")
    known = set(required) | {p for p in names if p.startswith("f_rest_")} | set(_NORMALS) | {ROW_KEY}
    extra = {p: np.array(vertex[p]) for p in vertex.dtype.names if p not in known}
    return GaussianScene(
        means=means,
        scales=scales,
        rotations=_unit_quaternions(raw_rotations).astype(np.float32),
        opacities=opacities,
        sh=sh,
        extra=extra,
    )
