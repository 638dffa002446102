"""glTF 2.0 Gaussian splats with the ``KHR_gaussian_splatting`` extension (Khronos), ``.glb``
and ``.gltf``, numpy only (written from the extension's specification; no code taken).

A splat cloud is one mesh primitive of mode POINTS whose ``extensions`` hold
``KHR_gaussian_splatting`` (``kernel``, ``colorSpace``, ``sortingMethod``, ``projection``),
with one accessor per attribute: ``POSITION``; ``KHR_gaussian_splatting:ROTATION`` (unit
quaternion, glTF's x, y, z, w order), ``:SCALE`` (standard deviations, linear), ``:OPACITY``
(activated, 0 to 1) and ``:SH_DEGREE_l_COEF_k`` (the RGB coefficient of degree l, order
m = k - l, in the 3DGS basis); plus ``COLOR_0``, the base colour as a fallback for viewers
without splats (linear, as glTF's colours are; alpha is the opacity).

glTF is Y-up with +Z at the asset's front; 3DGS PLY files are y-down, z-forward. As
PlayCanvas splat-transform does, the writer turns the Gaussians half a turn about z
(x and y change sign; the quaternions and the SH bands turn with them) and the reader
turns them back, so a file keeps the look of its PLY in either direction. We write
float32 for every attribute except ``COLOR_0`` (normalised bytes); the reader also takes
the normalised integer types the extension allows, and node transforms.
"""

from __future__ import annotations

import base64
import json
import os
import re
import struct
import urllib.parse
from pathlib import Path

import numpy as np

from ..core import GaussianScene
from ..core.geometry import quat_multiply
from ..core.sh import SH_C0, sh_band_rotations
from ..errors import InputError
from .atomic import atomic_write
from .checks import read_input_file, require_finite, require_writable_scene

EXTENSION = "KHR_gaussian_splatting"
PROPERTIES = {"kernel": "ellipse", "colorSpace": "srgb_rec709_display", "sortingMethod": "cameraDistance",
              "projection": "perspective"}
GLTF_ROTATION, GLTF_SCALE, GLTF_OPACITY = (f"{EXTENSION}:{name}" for name in ("ROTATION", "SCALE", "OPACITY"))
_SH_ATTRIBUTE = re.compile(rf"^{EXTENSION}:SH_DEGREE_(\d)_COEF_(\d+)$")
GLB_MAGIC, JSON_CHUNK, BIN_CHUNK = 0x46546C67, 0x4E4F534A, 0x004E4942
FLOAT, BYTE, UNSIGNED_BYTE, SHORT, UNSIGNED_SHORT = 5126, 5120, 5121, 5122, 5123
ARRAY_BUFFER = 34962
_COMPONENTS = {FLOAT: np.dtype("<f4"), BYTE: np.dtype("i1"), UNSIGNED_BYTE: np.dtype("u1"), SHORT: np.dtype("<i2"),
               UNSIGNED_SHORT: np.dtype("<u2"), 5125: np.dtype("<u4")}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
# What the extension allows each attribute to be: type, and component types (normalised or not).
_ALLOWED = {"POSITION": ("VEC3", {(FLOAT, False)}),
            GLTF_ROTATION: ("VEC4", {(FLOAT, False), (BYTE, True), (SHORT, True)}),
            GLTF_SCALE: ("VEC3", {(FLOAT, False), (UNSIGNED_BYTE, False), (UNSIGNED_BYTE, True), (UNSIGNED_SHORT, False),
                             (UNSIGNED_SHORT, True)}),
            GLTF_OPACITY: ("SCALAR", {(FLOAT, False), (UNSIGNED_BYTE, True), (UNSIGNED_SHORT, True)}),
            "COLOR_0": ("VEC4", {(FLOAT, False), (UNSIGNED_BYTE, True), (UNSIGNED_SHORT, True)})}
_HALF_TURN_Z = np.diag([-1.0, -1.0, 1.0])
_HALF_TURN_Z_QUAT = np.array([0.0, 0.0, 0.0, 1.0])  # wxyz: pi about z


def _half_turn(means, rotations, sh):
    """PLY axes <-> glTF axes: pi about z (its own inverse)."""
    degree = int(round(np.sqrt(sh.shape[1]))) - 1
    signs = np.concatenate([[1.0]] + [np.round(np.diag(m)) for m in sh_band_rotations(_HALF_TURN_Z, degree)])
    turned = quat_multiply(_HALF_TURN_Z_QUAT, np.asarray(rotations, dtype=np.float64))
    return (np.asarray(means, dtype=np.float64) * np.diag(_HALF_TURN_Z), turned,
            np.asarray(sh, dtype=np.float32) * signs.astype(np.float32)[None, :, None])


def _srgb_to_linear(c):
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _linear_to_srgb(c):
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(np.maximum(c, 0.0), 1 / 2.4) - 0.055)


# ---------------------------------------------------------------------------------------- writing

def write_gltf(path: str | os.PathLike, scene: GaussianScene) -> dict:
    """Write ``scene`` as a ``.glb`` (one file) or a ``.gltf`` (JSON, with its data in
    ``<name>.bin`` beside it), atomically. Lossless: float32 throughout."""
    path = Path(path)
    require_writable_scene(scene, f"{path}: cannot write")
    n = scene.num_gaussians
    if n == 0:
        raise InputError(f"{path}: the scene has no Gaussians, and a glTF accessor needs at least one element")
    means, quats, sh = _half_turn(scene.means, scene.rotations, scene.sh)
    base = np.clip(np.asarray(sh[:, 0], dtype=np.float64) * SH_C0 + 0.5, 0.0, 1.0)
    colour = np.empty((n, 4))
    colour[:, :3] = _srgb_to_linear(base)  # COLOR_0 is linear; the SH are sRGB display colours
    colour[:, 3] = np.asarray(scene.opacities, dtype=np.float64)
    quats /= np.maximum(np.linalg.norm(quats, axis=1, keepdims=True), 1e-12)
    attributes = [("POSITION", means.astype("<f4"), "VEC3"),
                  ("COLOR_0", np.clip(np.round(colour * 255.0), 0, 255).astype(np.uint8), "VEC4"),
                  (GLTF_ROTATION, quats[:, [1, 2, 3, 0]].astype("<f4"), "VEC4"),
                  (GLTF_SCALE, np.asarray(scene.scales, dtype="<f4"), "VEC3"),
                  (GLTF_OPACITY, np.asarray(scene.opacities, dtype="<f4"), "SCALAR")]
    for index in range(sh.shape[1]):
        degree = int(np.sqrt(index))
        attributes.append((f"{EXTENSION}:SH_DEGREE_{degree}_COEF_{index - degree * degree}",
                           np.ascontiguousarray(sh[:, index], dtype="<f4"), "VEC3"))
    views, accessors, chunks, offset = [], [], [], 0
    for index, (name, values, kind) in enumerate(attributes):
        data = values.tobytes()
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(data), "target": ARRAY_BUFFER})
        accessor = {"bufferView": index, "componentType": UNSIGNED_BYTE if values.dtype == np.uint8 else FLOAT,
                    "count": n, "type": kind}
        if name == "COLOR_0":
            accessor["normalized"] = True
        if name == "POSITION":  # required by glTF for positions
            accessor["min"] = [float(v) for v in values.min(axis=0)]
            accessor["max"] = [float(v) for v in values.max(axis=0)]
        accessors.append(accessor)
        chunks.append(data + b"\0" * (-len(data) % 4))
        offset += len(chunks[-1])
    binary = b"".join(chunks)
    document = {
        "asset": {"version": "2.0", "generator": "yonosplat"},
        "extensionsUsed": [EXTENSION],
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {name: i for i, (name, _, _) in enumerate(attributes)},
                                    "mode": 0, "extensions": {EXTENSION: dict(PROPERTIES)}}]}],
        "buffers": [{"byteLength": len(binary)}], "bufferViews": views, "accessors": accessors,
    }
    if path.suffix.lower() == ".gltf":
        data_file = path.with_suffix(".bin")
        document["buffers"][0]["uri"] = urllib.parse.quote(data_file.name)
        with atomic_write(data_file, "wb") as handle:
            handle.write(binary)
        with atomic_write(path, "w") as handle:
            json.dump(document, handle, indent=1)
    else:
        text = json.dumps(document, separators=(",", ":")).encode()
        text += b" " * (-len(text) % 4)
        with atomic_write(path, "wb") as handle:
            handle.write(struct.pack("<III", GLB_MAGIC, 2, 12 + 8 + len(text) + 8 + len(binary)))
            handle.write(struct.pack("<II", len(text), JSON_CHUNK) + text)
            handle.write(struct.pack("<II", len(binary), BIN_CHUNK) + binary)
    return {"format": "glTF", "quantised": None}


# ---------------------------------------------------------------------------------------- reading

def read_gltf(path: str | os.PathLike) -> GaussianScene:
    """Every Gaussian splat primitive of a ``.glb`` or ``.gltf`` (node transforms applied) -> one
    GaussianScene in PLY axes."""
    path = Path(path)
    raw = read_input_file(path, "a .glb or .gltf file")
    document, binary = _parse_glb(path, raw) if raw[:4] == b"glTF" else (_parse_json(path, raw), None)
    buffers = _Buffers(path, document, binary)
    required = set(document.get("extensionsRequired") or []) - {EXTENSION}
    if required:
        raise InputError(f"{path}: needs the glTF extension(s) {', '.join(sorted(required))}, which this reader does "
                         f"not support (compressed splats); re-export it without them")
    parts = []
    for primitive, matrix, where in _splat_primitives(path, document):
        parts.append(_read_primitive(path, document, buffers, primitive, where, matrix))
    if not parts:
        raise InputError(f"{path}: no mesh primitive has the {EXTENSION} extension, so the glTF holds no Gaussian "
                         f"splats")
    coefficients = min(part.sh.shape[1] for part in parts)  # primitives of different SH degrees: the lowest
    return GaussianScene(means=np.concatenate([part.means for part in parts]),
                         scales=np.concatenate([part.scales for part in parts]),
                         rotations=np.concatenate([part.rotations for part in parts]),
                         opacities=np.concatenate([part.opacities for part in parts]),
                         sh=np.concatenate([part.sh[:, :coefficients] for part in parts]))


def _parse_json(path: Path, raw: bytes) -> dict:
    try:
        document = json.loads(raw)
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: neither a .glb (no 'glTF' header) nor glTF JSON ({exc})") from None
    except RecursionError:
        raise InputError(f"{path}: the glTF JSON is nested too deeply to be a glTF document; the file is "
                         f"corrupt") from None
    asset = document.get("asset") if isinstance(document, dict) else None
    if not isinstance(asset, dict) or not str(asset.get("version", "")).startswith("2."):
        raise InputError(f"{path}: not a glTF 2.0 document (asset.version must be 2.x)")
    _check_document(path, document)
    return document


# The fields this reader uses, with what each must be: (array of the document, field, kind).
# Kinds: "index" an integer >= 0, "size" an integer >= 0, "indices" a list of those, "numbers:N"
# N finite numbers, "object", "text", "texts", "flag". Checked before anything is read, so a
# field of the wrong type is one line naming it, never a crash further in.
_FIELDS = {
    None: (("scene", "index"), ("scenes", "list"), ("nodes", "list"), ("meshes", "list"), ("accessors", "list"),
           ("bufferViews", "list"), ("buffers", "list"), ("extensionsRequired", "texts"),
           ("extensionsUsed", "texts")),
    "scenes": (("nodes", "indices"),),
    "nodes": (("children", "indices"), ("mesh", "index"), ("matrix", "numbers:16"), ("rotation", "numbers:4"),
              ("scale", "numbers:3"), ("translation", "numbers:3")),
    "meshes": (("primitives", "list"),),
    "accessors": (("bufferView", "index"), ("byteOffset", "size"), ("componentType", "index"), ("count", "size"),
                  ("type", "text"), ("normalized", "flag")),
    "bufferViews": (("buffer", "index"), ("byteOffset", "size"), ("byteLength", "size"), ("byteStride", "size")),
    "buffers": (("uri", "text"), ("byteLength", "size")),
}


def _check_document(path: Path, document: dict) -> None:
    def fail(where: str, wanted: str):
        raise InputError(f"{path}: {where} should be {wanted}; the glTF file is corrupt")

    def check(entry: dict, where: str, fields) -> None:
        for field, kind in fields:
            if field not in entry:
                continue
            value, at = entry[field], f"{where}{field}"
            is_int = isinstance(value, int) and not isinstance(value, bool)
            if kind in ("index", "size") and not (is_int and value >= 0):
                fail(at, "a whole number >= 0")
            elif kind == "list" and not isinstance(value, list):
                fail(at, "a list")
            elif kind == "indices" and not (isinstance(value, list) and all(
                    isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value)):
                fail(at, "a list of whole numbers >= 0")
            elif kind.startswith("numbers:") and not (isinstance(value, list) and len(value) == int(kind[8:]) and all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in value)):
                fail(at, f"{kind[8:]} finite numbers")
            elif kind == "text" and not isinstance(value, str):
                fail(at, "text")
            elif kind == "texts" and not (isinstance(value, list) and all(isinstance(v, str) for v in value)):
                fail(at, "a list of names")
            elif kind == "flag" and not isinstance(value, bool):
                fail(at, "true or false")

    check(document, "", _FIELDS[None])
    for array in ("scenes", "nodes", "meshes", "accessors", "bufferViews", "buffers"):
        for i, entry in enumerate(document.get(array) or []):
            if not isinstance(entry, dict):
                fail(f"{array}[{i}]", "an object")
            check(entry, f"{array}[{i}].", _FIELDS[array])
    scenes = document.get("scenes") or []
    if "scene" in document and document["scene"] >= len(scenes):
        fail("scene", f"the index of one of its {len(scenes)} scenes")
    for m, mesh in enumerate(document.get("meshes") or []):
        for p, primitive in enumerate(mesh.get("primitives") or []):
            where = f"meshes[{m}].primitives[{p}]"
            if not isinstance(primitive, dict):
                fail(where, "an object")
            mode = primitive.get("mode", 0)
            if not isinstance(mode, int) or isinstance(mode, bool):
                fail(f"{where}.mode", "a whole number")
            attributes = primitive.get("attributes", {})
            if not (isinstance(attributes, dict) and all(isinstance(v, int) and not isinstance(v, bool) and v >= 0
                                                         for v in attributes.values())):
                fail(f"{where}.attributes", "an object of accessor indices")
            extensions = primitive.get("extensions", {})
            if not isinstance(extensions, dict) or not isinstance(extensions.get(EXTENSION, {}), (dict, type(None))):
                fail(f"{where}.extensions", f"an object whose {EXTENSION} is an object")
    for v, view in enumerate(document.get("bufferViews") or []):
        stride = view.get("byteStride")
        if stride is not None and not (4 <= stride <= 252 and stride % 4 == 0):  # glTF 2.0's own bounds
            fail(f"bufferViews[{v}].byteStride", "a multiple of 4 from 4 to 252")


def _parse_glb(path: Path, raw: bytes) -> tuple[dict, bytes | None]:
    if len(raw) < 20:
        raise InputError(f"{path}: the .glb header is cut short ({len(raw)} bytes); the file is truncated")
    magic, version, length = struct.unpack_from("<III", raw)
    if version != 2:
        raise InputError(f"{path}: .glb version {version}; this reader knows glTF 2.0")
    if length > len(raw):
        raise InputError(f"{path}: the .glb header promises {length:,} bytes, the file has {len(raw):,}; it is "
                         f"truncated")
    chunks, offset = [], 12
    while offset + 8 <= length:
        size, kind = struct.unpack_from("<II", raw, offset)
        if offset + 8 + size > length:
            raise InputError(f"{path}: a .glb chunk runs past the end of the file; it is truncated")
        chunks.append((kind, raw[offset + 8: offset + 8 + size]))
        offset += 8 + size + (-size % 4)
    if not chunks or chunks[0][0] != JSON_CHUNK:
        raise InputError(f"{path}: the .glb does not start with a JSON chunk; the file is corrupt")
    binary = next((data for kind, data in chunks[1:] if kind == BIN_CHUNK), None)
    return _parse_json(path, chunks[0][1]), binary


class _Buffers:
    """The bytes of each glTF buffer: the .glb's BIN chunk, a data: URI or a file beside the .gltf."""

    def __init__(self, path: Path, document: dict, binary: bytes | None):
        self.path, self.document, self.binary, self.cache = path, document, binary, {}

    def get(self, index: int) -> bytes:
        if index in self.cache:
            return self.cache[index]
        buffers = self.document.get("buffers") or []
        if not 0 <= index < len(buffers):
            raise InputError(f"{self.path}: buffer {index} does not exist (there are {len(buffers)}); the file is "
                             f"corrupt")
        entry = buffers[index]
        uri = entry.get("uri")
        if uri is None:
            if self.binary is None:
                raise InputError(f"{self.path}: buffer {index} has no uri and there is no .glb binary chunk")
            data = self.binary
        elif uri.startswith("data:"):
            try:
                data = base64.b64decode(uri.split(",", 1)[1], validate=True)
            except (IndexError, ValueError):
                raise InputError(f"{self.path}: buffer {index}'s data: URI is not valid base64") from None
        else:
            external = self.path.parent / urllib.parse.unquote(uri)
            if not external.is_file():
                raise InputError(f"{self.path}: buffer {index} is in {external.name}, which is missing from "
                                 f"{external.parent}; copy it beside the .gltf")
            data = external.read_bytes()
        if len(data) < entry.get("byteLength", 0):
            raise InputError(f"{self.path}: buffer {index} holds {len(data):,} bytes, {entry.get('byteLength'):,} "
                             f"promised; it is truncated")
        self.cache[index] = data
        return data


def _splat_primitives(path: Path, document: dict):
    """(primitive, world matrix, "mesh M primitive P") of every splat primitive the scene shows."""
    nodes, meshes = document.get("nodes") or [], document.get("meshes") or []
    scenes = document.get("scenes") or []
    if scenes:
        roots = scenes[document.get("scene", 0) if 0 <= document.get("scene", 0) < len(scenes) else 0].get("nodes", [])
    else:  # no scene: every node that is no node's child
        children = {child for node in nodes for child in node.get("children", [])}
        roots = [i for i in range(len(nodes)) if i not in children]
    stack = [(index, np.eye(4), 0) for index in roots]
    while stack:
        index, parent, depth = stack.pop()
        if not 0 <= index < len(nodes) or depth > 64:
            raise InputError(f"{path}: node {index} does not exist or the node tree loops; the file is corrupt")
        node = nodes[index]
        world = parent @ _node_matrix(node)
        mesh = node.get("mesh")
        if mesh is not None:
            if not 0 <= mesh < len(meshes):
                raise InputError(f"{path}: node {index} names mesh {mesh}, which does not exist")
            for p, primitive in enumerate(meshes[mesh].get("primitives", [])):
                if EXTENSION in (primitive.get("extensions") or {}):
                    yield primitive, world, f"mesh {mesh} primitive {p}"
        stack.extend((child, world, depth + 1) for child in node.get("children", []))


def _node_matrix(node: dict) -> np.ndarray:
    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T  # column-major
    x, y, z, w = node.get("rotation", (0.0, 0.0, 0.0, 1.0))
    rotation = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    matrix = np.eye(4)
    matrix[:3, :3] = rotation * np.asarray(node.get("scale", (1.0, 1.0, 1.0)), dtype=np.float64)[None, :]
    matrix[:3, 3] = node.get("translation", (0.0, 0.0, 0.0))
    return matrix


def _read_primitive(path, document, buffers, primitive, where, matrix) -> GaussianScene:
    properties = primitive["extensions"][EXTENSION] or {}
    nested = set((properties.get("extensions") or {}))
    if nested:
        raise InputError(f"{path}: {where} uses {', '.join(sorted(nested))} (compressed splats), which this reader "
                         f"does not support")
    if primitive.get("mode", 4) != 0:
        raise InputError(f"{path}: {where} has mode {primitive.get('mode', 4)}; Gaussian splat primitives are POINTS "
                         f"(mode 0)")
    colour_space = properties.get("colorSpace", PROPERTIES["colorSpace"])
    if colour_space != "srgb_rec709_display":
        raise InputError(f"{path}: {where} has colorSpace {colour_space!r}; this reader takes srgb_rec709_display "
                         f"splats (those of 3DGS training) only")
    attributes = primitive.get("attributes") or {}
    if "POSITION" not in attributes:
        raise InputError(f"{path}: {where} has no POSITION attribute; the file is corrupt")
    count = _accessor(document, attributes["POSITION"]).get("count")

    def read(name):
        return _read_accessor(path, document, buffers, attributes[name], name, count)

    for name in ("POSITION", GLTF_ROTATION, GLTF_SCALE):
        if name not in attributes:
            raise InputError(f"{path}: {where} lacks the {name} attribute the extension requires")
    means = read("POSITION")
    quats = read(GLTF_ROTATION)[:, [3, 0, 1, 2]]  # xyzw -> wxyz
    scales = read(GLTF_SCALE)
    colour = read("COLOR_0") if "COLOR_0" in attributes else None
    if GLTF_OPACITY in attributes:
        opacities = read(GLTF_OPACITY)[:, 0]
    elif colour is not None:
        opacities = colour[:, 3]
    else:
        raise InputError(f"{path}: {where} lacks the {GLTF_OPACITY} attribute the extension requires")
    coefficients = _sh_coefficients(path, where, attributes)
    if coefficients:
        sh = np.stack([read(name) for name in coefficients], axis=1)
    elif colour is not None:  # only the viewers' fallback colour: its linear values back to sRGB SH
        sh = ((_linear_to_srgb(np.clip(colour[:, :3], 0, 1)) - 0.5) / SH_C0)[:, None, :]
    else:
        raise InputError(f"{path}: {where} has neither {EXTENSION}:SH_DEGREE_0_COEF_0 nor COLOR_0, so no colours")
    for what, values in (("positions", means), ("rotations", quats), ("scales", scales), ("opacities", opacities),
                         ("SH coefficients", sh)):
        require_finite(str(path), what, values, item="splat")
    if (scales < 0).any():
        raise InputError(f"{path}: {where} has negative scales (the first at splat "
                         f"{int(np.flatnonzero((scales < 0).any(axis=1))[0])}); glTF splat scales are linear and >= 0")
    outside = (opacities < -1e-6) | (opacities > 1 + 1e-6)
    if outside.any():
        raise InputError(f"{path}: {where} has opacities outside [0, 1] (the first at splat "
                         f"{int(np.flatnonzero(outside)[0])}); the file is corrupt")
    norms = np.linalg.norm(quats, axis=1, keepdims=True)
    quats = np.where(norms > 1e-12, quats / np.where(norms > 1e-12, norms, 1.0), np.array([1.0, 0.0, 0.0, 0.0]))
    means, quats, sh = _half_turn(means, quats, sh)
    scene = GaussianScene(means=means.astype(np.float32), scales=scales.astype(np.float32),
                          rotations=quats.astype(np.float32), opacities=np.clip(opacities, 0, 1).astype(np.float32),
                          sh=sh.astype(np.float32))
    if not np.allclose(matrix, np.eye(4)):  # the node transform acts in glTF axes
        if not abs(np.linalg.det(matrix[:3, :3])) > 1e-30:
            raise InputError(f"{path}: the node transform of {where} is not invertible (a zero scale); the file is "
                             f"corrupt")
        turn = np.diag([-1.0, -1.0, 1.0, 1.0])
        scene = scene.transformed(turn @ matrix @ turn)
    return scene


def _sh_coefficients(path, where, attributes) -> list[str]:
    """Attribute names of the SH coefficients in 3DGS order, checking whole degrees from 0."""
    found = {}
    for name in attributes:
        match = _SH_ATTRIBUTE.match(name)
        if match:
            found[(int(match.group(1)), int(match.group(2)))] = name
    degree = -1
    while all((degree + 1, k) in found for k in range(2 * degree + 3)) and degree < 3:
        degree += 1
    extra = set(found) - {(l, k) for l in range(degree + 1) for k in range(2 * l + 1)}
    if extra:
        l, k = min(extra)
        raise InputError(f"{path}: {where} has SH degree {l} coefficient {k}, but not every coefficient of degree "
                         f"{min(l, degree + 1)}; glTF splats hold whole SH degrees from 0 up")
    return [found[(l, k)] for l in range(degree + 1) for k in range(2 * l + 1)]


def _accessor(document, index) -> dict:
    accessors = document.get("accessors") or []
    return accessors[index] if isinstance(index, int) and 0 <= index < len(accessors) else {}


def _read_accessor(path, document, buffers, index, name, count) -> np.ndarray:
    """(count, width) float64 values of accessor ``index`` for attribute ``name``, checked
    against what the extension allows."""
    accessor = _accessor(document, index)
    if not accessor:
        raise InputError(f"{path}: attribute {name} names accessor {index}, which does not exist")
    kind, allowed = _ALLOWED.get(name, ("VEC3", {(FLOAT, False)}))
    component, normalised = accessor.get("componentType"), bool(accessor.get("normalized", False))
    if accessor.get("type") != kind or (component, normalised) not in allowed:
        wanted = " or ".join(f"{_component_name(c)}{' normalized' if n else ''}" for c, n in sorted(allowed))
        raise InputError(f"{path}: accessor {index} ({name}) is {accessor.get('type')} of "
                         f"{_component_name(component)}{' normalized' if normalised else ''}; the extension wants "
                         f"{kind} of {wanted}")
    if accessor.get("count") != count:
        raise InputError(f"{path}: accessor {index} ({name}) has {accessor.get('count')} elements, POSITION has "
                         f"{count}; every attribute needs one per splat")
    if "sparse" in accessor:
        raise InputError(f"{path}: accessor {index} ({name}) is sparse, which this reader does not support")
    dtype, width = _COMPONENTS[component], _WIDTH[kind]
    if "bufferView" not in accessor:  # glTF: an accessor without data is all zeros
        values = np.zeros((count, width))
    else:
        views = document.get("bufferViews") or []
        view_index = accessor["bufferView"]
        if not isinstance(view_index, int) or not 0 <= view_index < len(views):
            raise InputError(f"{path}: accessor {index} ({name}) names bufferView {view_index}, which does not exist")
        view = views[view_index]
        data = buffers.get(view.get("buffer", 0))
        start = view.get("byteOffset", 0) + accessor.get("byteOffset", 0)
        stride = view.get("byteStride") or dtype.itemsize * width
        end = start + stride * (count - 1) + dtype.itemsize * width
        if count and (end > view.get("byteOffset", 0) + view.get("byteLength", 0) or end > len(data)):
            raise InputError(f"{path}: accessor {index} ({name}) reads past the end of its data; the file is truncated "
                             f"or corrupt")
        values = np.ndarray((count, width), dtype=dtype, buffer=data, offset=start,
                            strides=(stride, dtype.itemsize)).astype(np.float64)
    if normalised:
        top = float(np.iinfo(dtype).max)
        values = np.maximum(values / top, -1.0)
    return values


def _component_name(component) -> str:
    return {FLOAT: "float", BYTE: "signed byte", UNSIGNED_BYTE: "unsigned byte", SHORT: "signed short",
            UNSIGNED_SHORT: "unsigned short", 5125: "unsigned int"}.get(component, f"componentType {component}")
