"""RealEstate10K chunks in the pixelSplat layout.

A dataset folder has ``train/`` and ``test/``; each holds chunk files ``*.torch`` and an
``index.json`` mapping scene key -> chunk file name. A chunk is ``torch.save`` of a list
of dicts, one per scene:

    key         str
    url         str (the source video; empty for synthetic scenes)
    timestamps  int64 tensor (F,)
    images      list of F uint8 1-D tensors, each an encoded JPEG or PNG file
    cameras     float32 tensor (F, 18): fx/W, fy/H, cx/W, cy/H, 0, 0, then the
                OpenCV world-to-camera 3x4 matrix, row-major
    depths      optional float16 tensor (F, H, W): z-depth in the camera frame, in the
                cameras' units, 0 where unknown (synthetic data; used by the depth loss)

Chunks are read with ``torch.load(weights_only=True)``, which refuses arbitrary pickled
objects, so a chunk from elsewhere cannot run code.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np
import torch

from ..errors import InputError
from ..io.atomic import atomic_write
from .scenes import SceneRecord

INDEX_FILE = "index.json"
CHUNK_SUFFIX = ".torch"
SPLITS = ("train", "test")
_REQUIRED = {"key": str, "url": str, "timestamps": torch.Tensor, "images": list, "cameras": torch.Tensor}


# ----------------------------------------------------------------- cameras and images


def encode_cameras(c2w: np.ndarray, intrinsics: np.ndarray) -> torch.Tensor:
    """(F, 4, 4) OpenCV c2w and (F, 3, 3) normalised K -> the (F, 18) float32 camera rows."""
    c2w = np.asarray(c2w, dtype=np.float64)
    k = np.asarray(intrinsics, dtype=np.float64)
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4) or k.shape != (c2w.shape[0], 3, 3):
        raise InputError(f"cameras: expected (F, 4, 4) poses and (F, 3, 3) intrinsics, got {c2w.shape} and {k.shape}")
    w2c = np.linalg.inv(c2w)
    rows = np.zeros((c2w.shape[0], 18), dtype=np.float64)
    rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3] = k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2]
    rows[:, 6:] = w2c[:, :3, :4].reshape(-1, 12)
    return torch.from_numpy(rows.astype(np.float32))


def decode_cameras(cameras: torch.Tensor | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, 18) camera rows -> (c2w (F, 4, 4) OpenCV, normalised K (F, 3, 3)), float64."""
    rows = np.asarray(cameras, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != 18:
        raise InputError(f"cameras: expected an (F, 18) array, got shape {rows.shape}")
    frames = rows.shape[0]
    k = np.zeros((frames, 3, 3))
    k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2], k[:, 2, 2] = rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3], 1.0
    w2c = np.tile(np.eye(4), (frames, 1, 1))
    w2c[:, :3, :4] = rows[:, 6:].reshape(frames, 3, 4)
    return np.linalg.inv(w2c), k


def encode_image(image: np.ndarray, fmt: str = "png", quality: int = 95) -> torch.Tensor:
    """uint8 (H, W, 3) RGB -> uint8 1-D tensor of PNG or JPEG file bytes."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise InputError(f"images must be uint8 (H, W, 3) RGB, got {image.dtype} {image.shape}")
    ext = {"png": ".png", "jpeg": ".jpg", "jpg": ".jpg"}.get(fmt.lower())
    if ext is None:
        raise InputError(f"image format must be png or jpeg, got {fmt!r}")
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if ext == ".jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    ok, buffer = cv2.imencode(ext, cv2.cvtColor(image, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise InputError(f"could not encode an image of shape {image.shape} as {fmt}")
    return torch.from_numpy(buffer.reshape(-1).copy())


def decode_image(data: torch.Tensor | bytes | np.ndarray, what: str = "image") -> np.ndarray:
    """Encoded JPEG/PNG bytes -> uint8 (H, W, 3) RGB."""
    if isinstance(data, torch.Tensor):
        data = data.numpy()
    buffer = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray)) else np.asarray(data, np.uint8)
    image = cv2.imdecode(buffer, cv2.IMREAD_COLOR) if buffer.size else None
    if image is None:
        raise InputError(f"{what}: the stored bytes are not a readable JPEG or PNG image; the chunk may be damaged")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def make_example(key: str, images: Sequence, c2w: np.ndarray, intrinsics: np.ndarray,
                 timestamps: Sequence[int] | None = None, url: str = "", fmt: str = "png",
                 depths: np.ndarray | None = None) -> dict:
    """One scene dict for a chunk. ``images`` are uint8 arrays or already-encoded bytes;
    ``depths`` (F, H, W), if given, are stored as float16 (non-finite values become 0)."""
    encoded = []
    for image in images:
        if isinstance(image, (bytes, bytearray)):
            encoded.append(torch.frombuffer(bytearray(image), dtype=torch.uint8))
        elif isinstance(image, torch.Tensor):
            encoded.append(image.to(torch.uint8).reshape(-1))
        else:
            encoded.append(encode_image(np.asarray(image), fmt))
    cameras = encode_cameras(c2w, intrinsics)
    if len(encoded) != cameras.shape[0]:
        raise InputError(f"scene {key}: {len(encoded)} images but {cameras.shape[0]} cameras")
    stamps = np.arange(len(encoded)) if timestamps is None else np.asarray(timestamps)
    example = {"key": str(key), "url": str(url), "timestamps": torch.as_tensor(stamps, dtype=torch.int64),
               "images": encoded, "cameras": cameras}
    if depths is not None:
        depths = np.asarray(depths, dtype=np.float32)
        depths = np.where(np.isfinite(depths) & (depths > 0) & (depths < 65000), depths, 0.0)  # float16 range
        example["depths"] = torch.from_numpy(depths.astype(np.float16))
    return example


# ----------------------------------------------------------------- chunk files


def write_chunk(path: str | os.PathLike, examples: Sequence[dict]) -> Path:
    """Write a chunk atomically (temporary name, then rename)."""
    for example in examples:
        _validate_example(example, str(path))
    with atomic_write(path, "wb") as handle:
        torch.save(list(examples), handle)
    return Path(path)


def read_chunk(path: str | os.PathLike) -> list[dict]:
    """Load a chunk safely; a damaged or foreign file raises InputError naming it."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"RE10K chunk {path} does not exist")
    try:
        examples = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for truncated or unsafe files
        raise InputError(
            f"RE10K chunk {path} cannot be read ({type(exc).__name__}: {str(exc).splitlines()[0][:200]}); "
            "it is damaged or not a chunk: regenerate or re-download it"
        ) from exc
    if not isinstance(examples, list):
        raise InputError(f"RE10K chunk {path} holds a {type(examples).__name__}, expected a list of scene dicts")
    for example in examples:
        _validate_example(example, str(path))
    return examples


def _validate_example(example, where: str) -> None:
    if not isinstance(example, dict):
        raise InputError(f"RE10K chunk {where}: an entry is a {type(example).__name__}, expected a dict")
    for name, kind in _REQUIRED.items():
        if not isinstance(example.get(name), kind):
            raise InputError(f"RE10K chunk {where}: scene {example.get('key', '?')!r} lacks {name!r} ({kind.__name__})")
    frames = len(example["images"])
    if tuple(example["cameras"].shape) != (frames, 18) or example["timestamps"].shape[0] != frames:
        raise InputError(
            f"RE10K chunk {where}: scene {example['key']!r} has {frames} images, cameras of shape "
            f"{tuple(example['cameras'].shape)} and {example['timestamps'].shape[0]} timestamps; they must agree"
        )
    depths = example.get("depths")
    if depths is not None and (not isinstance(depths, torch.Tensor) or depths.ndim != 3 or depths.shape[0] != frames):
        raise InputError(
            f"RE10K chunk {where}: scene {example['key']!r} has {frames} images but depths of shape "
            f"{tuple(getattr(depths, 'shape', ()))}; expected ({frames}, H, W)"
        )


def record_from_example(example: dict, source: str = "") -> SceneRecord:
    c2w, k = decode_cameras(example["cameras"])
    images = example["images"]
    key = example["key"]
    depths = example.get("depths")
    return SceneRecord(
        key=key, c2w=c2w, intrinsics=k, timestamps=example["timestamps"].numpy().astype(np.int64),
        load_image=lambda i: decode_image(images[i], f"{source}: scene {key} frame {i}"), source=source,
        load_depth=None if depths is None else (lambda i: depths[i].float().numpy()),
    )


# ----------------------------------------------------------------- index and scenes


def write_index(folder: str | os.PathLike, mapping: dict[str, str]) -> Path:
    path = Path(folder) / INDEX_FILE
    with atomic_write(path, "w") as handle:
        json.dump(dict(sorted(mapping.items())), handle, indent=1)
    return path


def read_index(folder: str | os.PathLike) -> dict[str, str]:
    path = Path(folder) / INDEX_FILE
    try:
        mapping = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path} does not exist; an RE10K split folder needs index.json beside its chunks") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path} is not valid JSON ({exc}); regenerate the index") from exc
    if not isinstance(mapping, dict) or not all(isinstance(v, str) for v in mapping.values()):
        raise InputError(f"{path} must map scene keys to chunk file names")
    return mapping


def split_folder(root: str | os.PathLike, split: str | None) -> Path:
    """``root/split`` when it exists, else ``root`` itself (a split folder given directly)."""
    root = Path(root)
    if split and (root / split).is_dir():
        return root / split
    return root


def chunk_files(folder: str | os.PathLike) -> list[Path]:
    return sorted(Path(folder).glob(f"*{CHUNK_SUFFIX}"))


def iter_scenes(root: str | os.PathLike, split: str | None = "train") -> Iterator[SceneRecord]:
    """Every scene of ``root/split`` (or of ``root`` if it holds chunks itself), chunk by chunk."""
    folder = split_folder(root, split)
    chunks = chunk_files(folder)
    if not chunks:
        raise InputError(f"no RE10K chunks (*{CHUNK_SUFFIX}) in {folder}")
    for chunk in chunks:
        for example in read_chunk(chunk):
            yield record_from_example(example, str(chunk))


# ----------------------------------------------------------------- evaluation index


def write_eval_index(path: str | os.PathLike, views: dict[str, dict[str, list[int]]]) -> Path:
    """{scene: {"context": [frame, ...], "target": [frame, ...]}} as JSON, atomically."""
    _validate_eval_index(views, str(path))
    clean = {key: {"context": [int(i) for i in v["context"]], "target": [int(i) for i in v["target"]]}
             for key, v in views.items()}
    with atomic_write(path, "w") as handle:
        json.dump(clean, handle, indent=1)
    return Path(path)


def read_eval_index(path: str | os.PathLike) -> dict[str, dict[str, list[int]]]:
    path = Path(path)
    try:
        views = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"evaluation index {path} does not exist") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"evaluation index {path} is not valid JSON ({exc})") from exc
    if isinstance(views, dict):
        # pixelSplat's published indices mark scenes without a usable split as null: skip them.
        views = {key: entry for key, entry in views.items() if entry is not None}
    _validate_eval_index(views, str(path))
    return views


def _validate_eval_index(views, where: str) -> None:
    if not isinstance(views, dict):
        raise InputError(f"evaluation index {where}: expected an object mapping scene keys to views")
    for key, entry in views.items():
        if not isinstance(entry, dict) or not {"context", "target"} <= set(entry):
            raise InputError(f"evaluation index {where}: scene {key!r} needs \"context\" and \"target\" lists")
        for part in ("context", "target"):
            if not isinstance(entry[part], list) or not all(isinstance(i, int) and i >= 0 for i in entry[part]):
                raise InputError(f"evaluation index {where}: scene {key!r} {part} must be a list of frame numbers")
