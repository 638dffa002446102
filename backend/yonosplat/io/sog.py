"""PlayCanvas SOG ("spatially ordered Gaussians", version 2): lossless WebP images and a
``meta.json``, bundled as a ``.sog`` zip or laid out in a folder. numpy, plus Pillow for
WebP (written from the format's description and the public readers; no code taken).

Every image holds one splat per pixel, row by row, in the same order; the images are
``width = ceil(sqrt(n) / 4) * 4`` by ``height = ceil(n / width / 4) * 4``:
- ``means_l.webp`` / ``means_u.webp``: the low and high bytes of 16-bit positions,
  x, y, z in r, g, b, of ``sign(v) log(|v| + 1)`` between meta's ``mins`` and ``maxs``;
- ``quats.webp``: the quaternion (w, x, y, z order) as the three components other than
  the largest, each ``v sqrt(2)`` mapped from [-1, 1] to a byte, the largest one's index
  plus 252 in alpha (it is rebuilt positive from the unit length);
- ``scales.webp``: per axis, an index into meta's 256 log scales;
- ``sh0.webp``: per colour channel an index into meta's 256 base-colour SH coefficients,
  opacity in alpha;
- with SH bands, ``shN_labels.webp``: a 16-bit palette index (low byte in r, high in g),
  and ``shN_centroids.webp``: 64 palette entries a row, each entry ``coefficients``
  pixels wide (one per coefficient; r, g, b index meta's 256 SH values).

Axes are the PLY's, as splat-transform writes them. Splats are written in Morton order
(nearby splats in nearby pixels, which is what lets WebP compress the images); readers get
them in that order.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ..core import GaussianScene
from ..errors import InputError
from . import codebooks
from .atomic import atomic_write
from .checks import read_input_file, require_finite, require_writable_scene

VERSION = 2
META = "meta.json"
PALETTE_ROW = 64  # palette entries per row of shN_centroids.webp
MAX_PALETTE = 64 * 1024
# A bundle member may unpack to at most this many times its packed size, beyond a floor: WebP
# does not deflate further and meta.json a few times, so more is a zip bomb, refused before
# a byte is unpacked (zipfile never unpacks more than a member's stated size).
_MAX_UNPACK_RATIO, _UNPACK_FLOOR = 100, 16 << 20
MAX_SIDE = 16383  # WebP's largest image side
_SQRT2 = np.sqrt(2.0)
# WebP's lossless effort: libwebp's own default for its one-call lossless encoder.
_WEBP_OPTIONS = {"lossless": True, "exact": True, "quality": 70, "method": 4}
_FILES = {"means": ("means_l.webp", "means_u.webp"), "scales": ("scales.webp",), "quats": ("quats.webp",),
          "sh0": ("sh0.webp",), "shN": ("shN_centroids.webp", "shN_labels.webp")}


def _pillow(path):
    try:
        from PIL import Image, features
    except ImportError:
        raise InputError(f"{path}: SOG stores its splats as WebP images, which need the Pillow package; install it "
                         f"(pip install pillow, or Install Dependencies in the add-on's preferences)") from None
    if not features.check("webp"):
        raise InputError(f"{path}: this Pillow was built without WebP; install a Pillow wheel from PyPI")
    return Image


def image_size(count: int) -> tuple[int, int]:
    """(width, height) of the images for ``count`` splats, multiples of 4."""
    width = max(4, int(np.ceil(np.sqrt(count) / 4)) * 4)
    return width, max(4, int(np.ceil(count / width / 4)) * 4)


def palette_size(count: int) -> int:
    """Entries of the SH palette: 1,024 per power of two of 1,024 splats, at most 65,536."""
    return int(min(64.0, 2.0 ** np.floor(np.log2(max(count, 1) / 1024))) * 1024)


def log_encode(values):
    return np.sign(values) * np.log1p(np.abs(values))


def log_decode(values):
    return np.sign(values) * np.expm1(np.abs(values))


def morton_order(means: np.ndarray) -> np.ndarray:
    """Indices that sort the positions along a Z-order curve of 2^21 cells an axis."""
    means = np.asarray(means, dtype=np.float64)
    if len(means) == 0:
        return np.zeros(0, dtype=np.int64)
    low, high = means.min(axis=0), means.max(axis=0)
    span = np.where(high - low > 0, high - low, 1.0)
    cells = np.minimum(((means - low) / span * (1 << 21)).astype(np.uint64), np.uint64((1 << 21) - 1))
    code = np.zeros(len(means), dtype=np.uint64)
    for axis in range(3):
        code |= _spread_bits(cells[:, axis]) << np.uint64(axis)
    return np.argsort(code, kind="stable")


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """21 bits b20..b0 -> b20 0 0 b19 0 0 ... b0 (for interleaving three axes)."""
    v = v & np.uint64(0x1FFFFF)
    for shift, mask in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                        (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):
        v = (v | (v << np.uint64(shift))) & np.uint64(mask)
    return v


# ---------------------------------------------------------------------------------------- writing

def _fixed_date_entry(name: str) -> zipfile.ZipInfo:
    """A zip entry stamped with zip's earliest date instead of the clock, so that the same
    splats always make the same file."""
    entry = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
    entry.compress_type = zipfile.ZIP_STORED
    entry.external_attr = 0o644 << 16  # rw-r--r-- when unpacked
    return entry


def write_sog(path: str | os.PathLike, scene: GaussianScene, iterations: int = 10) -> dict:
    """Write ``scene`` as SOG: a ``.sog`` zip, or the images beside ``path`` when it is a
    folder's ``meta.json``. Returns what was quantised."""
    path = Path(path)
    require_writable_scene(scene, f"{path}: cannot write")
    Image = _pillow(path)
    n = scene.num_gaussians
    width, height = image_size(n)
    if width > MAX_SIDE or height > MAX_SIDE:
        raise InputError(f"{path}: {n:,} splats need {width}x{height} images, beyond WebP's {MAX_SIDE} pixels a side; "
                         f"write a smaller scene or another format")
    order = morton_order(scene.means)
    scene = scene[order]
    images, meta = {}, {"version": VERSION, "asset": {"generator": "yonosplat"}, "count": n}

    def texture(columns: list[np.ndarray], alpha=255) -> np.ndarray:
        pixels = np.zeros((width * height, 4), dtype=np.uint8)
        for channel, values in enumerate(columns):
            pixels[:n, channel] = values
        pixels[:n, 3] = alpha
        return pixels.reshape(height, width, 4)

    # Positions: 16 bits of the log-encoded coordinate between its extremes.
    encoded = log_encode(np.asarray(scene.means, dtype=np.float64))
    mins = encoded.min(axis=0) if n else np.zeros(3)
    maxs = encoded.max(axis=0) if n else np.zeros(3)
    span = np.where(maxs - mins > 0, maxs - mins, 1.0)
    fixed = np.clip(np.round((encoded - mins) / span * 65535.0), 0, 65535).astype(np.uint16)
    images["means_l.webp"] = texture([fixed[:, a] & 0xFF for a in range(3)])
    images["means_u.webp"] = texture([fixed[:, a] >> 8 for a in range(3)])
    meta["means"] = {"mins": mins.tolist(), "maxs": maxs.tolist(), "files": list(_FILES["means"])}

    quats, largest = _smallest_three(np.asarray(scene.rotations, dtype=np.float64))
    images["quats.webp"] = texture([quats[:, i] for i in range(3)], alpha=252 + largest)
    meta["quats"] = {"files": list(_FILES["quats"])}

    log_scales = np.log(np.maximum(np.asarray(scene.scales, dtype=np.float64), 1e-30))
    scale_book = codebooks.scalar_codebook(log_scales)
    scale_labels = codebooks.nearest_entry(log_scales, scale_book)
    images["scales.webp"] = texture([scale_labels[:, a] for a in range(3)])
    meta["scales"] = {"codebook": _floats(scale_book), "files": list(_FILES["scales"])}

    dc = np.asarray(scene.sh[:, 0], dtype=np.float64)
    colour_book = codebooks.scalar_codebook(dc)
    colour_labels = codebooks.nearest_entry(dc, colour_book)
    opacity = np.clip(np.round(np.asarray(scene.opacities, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)
    images["sh0.webp"] = texture([colour_labels[:, c] for c in range(3)], alpha=opacity)
    meta["sh0"] = {"codebook": _floats(colour_book), "files": list(_FILES["sh0"])}

    degree = scene.sh_degree
    if degree and n:
        meta["shN"] = _write_palette(scene, degree, iterations, images, texture)

    encoded_images = _encode_all(Image, images)
    meta_bytes = json.dumps(meta, separators=(",", ":")).encode()
    if path.name.lower() == META:
        for name, data in encoded_images.items():
            with atomic_write(path.parent / name, "wb") as handle:
                handle.write(data)
        with atomic_write(path, "wb") as handle:
            handle.write(meta_bytes)
    else:
        with atomic_write(path, "wb") as handle, zipfile.ZipFile(handle, "w", zipfile.ZIP_STORED) as bundle:
            for name, data in {META: meta_bytes, **encoded_images}.items():
                bundle.writestr(_fixed_date_entry(name), data)
    sh_note = f", SH bands a palette of {meta['shN']['count']:,} entries" if "shN" in meta else ""
    return {"format": "SOG", "quantised": "positions to 16 bits a coordinate (log-encoded), scales and colours to "
            f"256-entry codebooks, opacities and rotations to 8 bits{sh_note}"}


def _smallest_three(quats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) wxyz -> ((N, 3) bytes of the three smaller components, index of the largest)."""
    quats = quats / np.maximum(np.linalg.norm(quats, axis=1, keepdims=True), 1e-12)
    largest = np.argmax(np.abs(quats), axis=1)
    quats = quats * np.where(np.take_along_axis(quats, largest[:, None], 1) < 0, -_SQRT2, _SQRT2)
    others = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])[largest]
    kept = np.take_along_axis(quats, others, 1)
    return np.clip(np.round((kept * 0.5 + 0.5) * 255.0), 0, 255).astype(np.uint8), largest.astype(np.uint8)


def _write_palette(scene, degree, iterations, images, texture) -> dict:
    """The SH bands as a k-means palette: labels per splat, entries as codebook indices."""
    n = scene.num_gaussians
    coefficients = (degree + 1) ** 2 - 1
    # One vector a splat, channel-major as in the PLY's f_rest: all red coefficients first.
    rest = np.ascontiguousarray(np.swapaxes(np.asarray(scene.sh[:, 1:], dtype=np.float32), 1, 2)).reshape(n, -1)
    entries, labels = codebooks.palette(rest, palette_size(n), iterations)
    book = codebooks.scalar_codebook(entries)
    entry_labels = codebooks.nearest_entry(entries, book).reshape(len(entries), 3, coefficients)
    rows = -(-len(entries) // PALETTE_ROW)
    centroids = np.zeros((rows * PALETTE_ROW, coefficients, 4), dtype=np.uint8)
    centroids[: len(entries), :, :3] = np.swapaxes(entry_labels, 1, 2)
    centroids[: len(entries), :, 3] = 255
    images["shN_centroids.webp"] = centroids.reshape(rows, PALETTE_ROW * coefficients, 4)
    images["shN_labels.webp"] = texture([labels & 0xFF, labels >> 8, np.zeros(n, np.uint8)])
    return {"count": len(entries), "bands": degree, "codebook": _floats(book), "files": list(_FILES["shN"])}


def _floats(values) -> list[float]:
    return [float(v) for v in np.asarray(values, dtype=np.float32)]


def _encode_all(Image, images: dict) -> dict:
    """Lossless WebP bytes of each RGBA image, on a thread per core (libwebp runs outside the GIL)."""
    def encode(pixels):
        buffer = io.BytesIO()
        Image.fromarray(pixels, "RGBA").save(buffer, "WEBP", **_WEBP_OPTIONS)
        return buffer.getvalue()

    with ThreadPoolExecutor(max_workers=min(len(images), os.cpu_count() or 1)) as pool:
        return dict(zip(images, pool.map(encode, images.values())))


# ---------------------------------------------------------------------------------------- reading

def read_sog(path: str | os.PathLike) -> GaussianScene:
    """A ``.sog`` bundle, or a folder's ``meta.json`` with its images, -> GaussianScene."""
    path = Path(path)
    files = _Files(path)
    meta = _parse_meta(path, files.read(META))
    Image = _pillow(path)
    n = meta["count"]

    def decode(name: str) -> np.ndarray:
        """(height, width, 4) RGBA pixels of the member ``name``."""
        data = files.read(name)
        try:
            with Image.open(io.BytesIO(data)) as decoded:
                if decoded.format != "WEBP":
                    raise InputError(f"{path}: {name} is a {decoded.format} image, not WebP; the file is corrupt")
                return np.asarray(decoded.convert("RGBA"))
        except InputError:
            raise
        except Image.DecompressionBombError:
            raise InputError(f"{path}: {name} claims more pixels than a SOG image can hold (a decompression "
                             f"bomb?); the file is corrupt") from None
        except (OSError, ValueError) as exc:
            raise InputError(f"{path}: {name} is not a readable WebP image ({exc}); the file is corrupt") from None

    def image(name: str) -> np.ndarray:
        """(n, 4): the pixel of each splat."""
        pixels = decode(name)
        if pixels.shape[0] * pixels.shape[1] < n:
            raise InputError(f"{path}: {name} is {pixels.shape[1]}x{pixels.shape[0]} pixels, too small for "
                             f"{n:,} splats; the file is corrupt")
        return pixels.reshape(-1, 4)[:n]

    low, high = image(meta["means"]["files"][0]), image(meta["means"]["files"][1])
    fixed = low[:, :3].astype(np.float64) + 256.0 * high[:, :3]
    mins, maxs = np.array(meta["means"]["mins"]), np.array(meta["means"]["maxs"])
    means = log_decode(mins + (maxs - mins) * fixed / 65535.0)

    quats = image(meta["quats"]["files"][0])
    rotations = _decode_quats(path, quats)

    scales = np.exp(_lookup(path, "scales", meta["scales"]["codebook"], image(meta["scales"]["files"][0])[:, :3]))
    sh0 = image(meta["sh0"]["files"][0])
    dc = _lookup(path, "sh0", meta["sh0"]["codebook"], sh0[:, :3])
    opacities = sh0[:, 3] / 255.0
    sh = dc[:, None, :]
    if "shN" in meta:
        sh = np.concatenate([sh, _read_palette(path, meta["shN"], n, image, decode)], axis=1)
    return GaussianScene(means=means.astype(np.float32), scales=scales.astype(np.float32),
                         rotations=rotations.astype(np.float32), opacities=opacities.astype(np.float32),
                         sh=sh.astype(np.float32))


class _Files:
    """The members of a SOG: a zip's entries (beside its meta.json) or a folder's files."""

    def __init__(self, path: Path):
        self.path = path
        self.bundle = None
        if path.name.lower() == META:
            self.folder = path.parent
            return
        raw = read_input_file(path, "a .sog file")
        try:
            self.bundle = zipfile.ZipFile(io.BytesIO(raw))
        except zipfile.BadZipFile:
            raise InputError(f"{path}: not a zip file, so not a .sog bundle; pass a .sog or a SOG folder's "
                             f"meta.json") from None
        metas = sorted((name for name in self.bundle.namelist() if name.rsplit("/", 1)[-1] == META), key=len)
        if not metas:
            raise InputError(f"{path}: the zip holds no {META}, so it is not a SOG bundle")
        self.prefix = metas[0][: -len(META)]

    def read(self, name: str) -> bytes:
        if self.bundle is None:
            member = self.folder / name
            if name == META:
                return read_input_file(member, "a SOG folder's meta.json")
            if not member.is_file():
                raise InputError(f"{self.path}: names {name}, which is not in {self.folder}; the SOG folder is "
                                 f"incomplete")
            return member.read_bytes()
        try:
            info = self.bundle.getinfo(self.prefix + name)
            if info.file_size > max(_UNPACK_FLOOR, _MAX_UNPACK_RATIO * info.compress_size):
                raise InputError(f"{self.path}: {name} would unpack from {info.compress_size:,} to "
                                 f"{info.file_size:,} bytes, more than a SOG member can be (a zip bomb?); the file "
                                 f"is corrupt")
            return self.bundle.read(info)
        except KeyError:
            raise InputError(f"{self.path}: {META} names {name}, which the bundle does not hold; the file is "
                             f"incomplete") from None
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise InputError(f"{self.path}: {name} cannot be read from the zip ({exc}); the file is corrupt") from None


def _parse_meta(path: Path, raw: bytes) -> dict:
    try:
        meta = json.loads(raw)
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: {META} is not JSON ({exc}); the file is corrupt") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path}: {META} is not a JSON object; not a SOG file")
    if meta.get("version") != VERSION:
        found = "no version (SOG version 1)" if "version" not in meta else f"version {meta['version']!r}"
        raise InputError(f"{path}: {META} has {found}; this reader knows SOG version {VERSION} (re-export it with "
                         f"a current splat-transform or SuperSplat)")
    count = meta.get("count")
    if not isinstance(count, int) or isinstance(count, bool) or count < 0:
        raise InputError(f"{path}: {META} has no valid splat count ({count!r}); the file is corrupt")
    required = {"means": ("mins", "maxs", "files"), "scales": ("codebook", "files"), "quats": ("files",),
                "sh0": ("codebook", "files")}
    if "shN" in meta:
        required["shN"] = ("count", "bands", "codebook", "files")
    for section, keys in required.items():
        entry = meta.get(section)
        missing = [key for key in keys if not isinstance(entry, dict) or key not in entry]
        if missing:
            raise InputError(f"{path}: {META} lacks {section}.{missing[0]}; the file is corrupt or not SOG")
        if not isinstance(entry["files"], list) or len(entry["files"]) < len(_FILES[section]) or \
                not all(isinstance(name, str) for name in entry["files"]):
            raise InputError(f"{path}: {META}'s {section}.files should name {len(_FILES[section])} image(s)")
    for key in ("mins", "maxs"):
        values = meta["means"][key]
        if not (isinstance(values, list) and len(values) == 3):
            raise InputError(f"{path}: {META}'s means.{key} should hold 3 numbers")
        require_finite(str(path), f"means.{key}", _number_list(path, f"means.{key}", values), item="axis")
    for section in ("scales", "sh0", "shN"):
        if section in meta:
            book = meta[section]["codebook"]
            if not isinstance(book, list) or not book:
                raise InputError(f"{path}: {META}'s {section}.codebook should be a list of numbers")
            require_finite(str(path), f"{section}.codebook", _number_list(path, f"{section}.codebook", book),
                           item="entry")
    if "shN" in meta and meta["shN"]["bands"] not in (1, 2, 3):
        raise InputError(f"{path}: {META}'s shN.bands is {meta['shN']['bands']!r}; SOG holds SH degrees 1 to 3")
    return meta


def _number_list(path, where: str, values: list) -> np.ndarray:
    """A meta.json list as a flat float64 array, or one line if any entry is not a plain number."""
    if not all(isinstance(value, (int, float)) and not isinstance(value, bool) for value in values):
        raise InputError(f"{path}: {META}'s {where} should hold plain numbers only; the file is corrupt")
    return np.asarray(values, dtype=np.float64)


def _lookup(path, section: str, codebook, labels: np.ndarray) -> np.ndarray:
    book = np.asarray(codebook, dtype=np.float64)
    if len(labels) and labels.max() >= len(book):
        splat = int(np.flatnonzero((labels >= len(book)).any(axis=1))[0])
        raise InputError(f"{path}: {section} codebook index {int(labels.max())} is out of range (the codebook has "
                         f"{len(book)} entries), the first at splat {splat}; the file is corrupt")
    return book[labels]


def _decode_quats(path, pixels: np.ndarray) -> np.ndarray:
    tag = pixels[:, 3].astype(np.int64) - 252
    if len(tag) and (tag < 0).any():
        splat = int(np.flatnonzero(tag < 0)[0])
        raise InputError(f"{path}: quats.webp alpha {int(pixels[splat, 3])} at splat {splat}; it must be 252-255 "
                         f"(the largest component); the file is corrupt")
    kept = (pixels[:, :3] / 255.0 * 2.0 - 1.0) / _SQRT2
    quats = np.zeros((len(pixels), 4))
    others = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])[tag]
    np.put_along_axis(quats, others, kept, 1)
    quats[np.arange(len(quats)), tag] = np.sqrt(np.maximum(0.0, 1.0 - np.sum(kept * kept, axis=1)))
    return quats / np.maximum(np.linalg.norm(quats, axis=1, keepdims=True), 1e-12)


def _read_palette(path, section: dict, n: int, image, decode) -> np.ndarray:
    """(n, K - 1, 3) SH coefficients from the palette labels and entries."""
    degree = section["bands"]
    coefficients = (degree + 1) ** 2 - 1
    entries = section["count"]
    if not isinstance(entries, int) or isinstance(entries, bool) or not 1 <= entries <= MAX_PALETTE:
        raise InputError(f"{path}: {META}'s shN.count is {entries!r}; a SOG palette has 1 to {MAX_PALETTE:,} entries")
    rows = -(-entries // PALETTE_ROW)
    centroids = decode(section["files"][0])
    if centroids.shape[1] != PALETTE_ROW * coefficients or centroids.shape[0] < rows:
        raise InputError(f"{path}: {section['files'][0]} is {centroids.shape[1]}x{centroids.shape[0]} pixels; "
                         f"{entries:,} entries of SH degree {degree} need {PALETTE_ROW * coefficients}x{rows}; "
                         f"the file is corrupt")
    indices = centroids.reshape(-1, coefficients, 4)[:entries, :, :3]
    table = _lookup(path, "shN", section["codebook"], indices.reshape(-1, 3)).reshape(entries, coefficients, 3)
    labels_pixels = image(section["files"][1])
    labels = labels_pixels[:, 0].astype(np.int64) | (labels_pixels[:, 1].astype(np.int64) << 8)
    if n and labels.max() >= entries:
        splat = int(np.flatnonzero(labels >= entries)[0])
        raise InputError(f"{path}: shN palette index {int(labels[splat])} at splat {splat} is out of range (the "
                         f"palette has {entries:,} entries); the file is corrupt")
    return table[labels]
