"""nerfstudio / DL3DV scene folders as training data.

One scene = a folder with ``transforms.json`` and its images (usually ``images/``):

    {"fl_x", "fl_y", "cx", "cy", "w", "h": pixels of the full-size images (shared),
     "frames": [{"file_path": "images/frame_00001.png",
                 "transform_matrix": 4x4 camera-to-world in OpenGL axes}, ...]}

Frames may name depth maps (nerfstudio's ``depth_file_path``: z-depth as a 16-bit PNG or
a .npy array, times ``depth_unit_scale_factor``, 1e-3 by default); when every frame does,
the scene carries depth for the point-map loss of `yonosplat train --depth-weight`.

The file itself is parsed by yonosplat.io.cameras (read_transforms / write_transforms:
per-frame intrinsics, camera_angle_x, the OpenGL <-> OpenCV axes); this module turns a
folder into a SceneRecord. Lens distortion coefficients (k1, k2, p1, p2), when present,
are ignored: DL3DV's are zero after its undistortion step. Frames are ordered by natural
sort of their file names, which is the capture order for DL3DV and ``ns-process-data``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np
from PIL import Image

from ..errors import InputError
from ..io.atomic import atomic_write
from ..io.cameras import read_transforms, write_transforms
from ..io.images import load_image as load_image_file
from ..io.sequence import natural_sort_key
from .scenes import SceneRecord, normalized_k

TRANSFORMS_FILE = "transforms.json"


def read_scene(folder: str | os.PathLike, key: str | None = None) -> SceneRecord:
    """Read one scene folder (or a transforms.json path) into a SceneRecord."""
    path = Path(folder)
    if path.is_dir():
        path = path / TRANSFORMS_FILE
    folder = path.parent
    frames = sorted(read_transforms(path), key=lambda f: natural_sort_key(f.file_path))
    paths = [_resolve_image(folder, frame.file_path) for frame in frames]
    k = np.stack([normalized_k(f.K[0, 0], f.K[1, 1], f.K[0, 2], f.K[1, 2], f.width, f.height) for f in frames])
    with_depth = all(f.depth_path is not None for f in frames)
    return SceneRecord(
        key=key or folder.name, c2w=np.stack([f.c2w for f in frames]), intrinsics=k,
        timestamps=np.arange(len(frames), dtype=np.int64), load_image=lambda i: load_image_file(paths[i]),
        source=str(folder),
        load_depth=(lambda i: load_depth_map(frames[i].depth_path, frames[i].depth_scale)) if with_depth else None,
    )


def load_depth_map(path: Path, scale: float) -> np.ndarray:
    """A nerfstudio depth map -> float32 (H, W) z-depth in scene units (0 = unknown)."""
    if not path.is_file():
        raise InputError(f"depth map {path} (a depth_file_path of transforms.json) does not exist")
    if path.suffix.lower() == ".npy":
        try:
            raw = np.load(path, allow_pickle=False)  # never unpickle objects from a data file
        except (ValueError, OSError) as exc:
            raise InputError(f"depth map {path} cannot be read as a numeric .npy array ({exc})") from None
    else:
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise InputError(f"depth map {path} cannot be decoded; use a 16-bit PNG or a .npy array")
    raw = np.squeeze(np.asarray(raw))
    if raw.ndim != 2 or not np.issubdtype(raw.dtype, np.number):
        raise InputError(f"depth map {path} holds an array of shape {raw.shape} ({raw.dtype}); expected one (H, W) map")
    depth = raw.astype(np.float32) * np.float32(scale)
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)


def _resolve_image(folder: Path, file_path: str) -> Path:
    candidate = folder / file_path
    if candidate.is_file():
        return candidate
    for ext in (".png", ".jpg", ".jpeg"):  # Blender-NeRF style paths omit the extension
        if candidate.with_name(candidate.name + ext).is_file():
            return candidate.with_name(candidate.name + ext)
    raise InputError(f"{folder / TRANSFORMS_FILE} lists {file_path}, which is not in {folder}")


def write_scene(folder: str | os.PathLike, images: Sequence, c2w: np.ndarray, k_pixels: np.ndarray,
                image_names: Sequence[str] | None = None, depths: np.ndarray | None = None) -> Path:
    """Write a scene folder: ``images/`` plus transforms.json (shared intrinsics, OpenGL c2w).

    ``images`` are uint8 (H, W, 3) arrays or encoded PNG/JPEG bytes (written as they are).
    ``k_pixels`` is one (3, 3) pixel K shared by all frames. ``depths`` (F, H, W), z-depth in
    the poses' units, go to ``depth/`` as float32 .npy files named by each frame's
    ``depth_file_path`` (with ``depth_unit_scale_factor`` 1). Every file is written atomically.
    """
    folder = Path(folder)
    k = np.asarray(k_pixels, dtype=np.float64)
    c2w = np.asarray(c2w, dtype=np.float64)
    if k.shape != (3, 3) or c2w.ndim != 3 or c2w.shape[1:] != (4, 4) or len(images) != c2w.shape[0]:
        raise InputError(f"write_scene: need one K (3, 3) and (F, 4, 4) poses for F images, got K {k.shape}, "
                         f"poses {c2w.shape} and {len(images)} images")
    names = list(image_names) if image_names is not None else [f"frame_{i:05d}.png" for i in range(len(images))]
    if depths is not None:
        depths = np.asarray(depths, dtype=np.float32)
        if depths.ndim != 3 or len(depths) != len(names):
            raise InputError(f"write_scene {folder}: depths of shape {depths.shape} for {len(names)} frames; "
                             "expected one (H, W) map per frame")
    width = height = None
    for name, image in zip(names, images):
        target = folder / "images" / name
        if isinstance(image, (bytes, bytearray)):
            with atomic_write(target, "wb") as handle:
                handle.write(image)
            with Image.open(target) as opened:
                size = opened.size
        else:
            array = np.asarray(image)
            with atomic_write(target, "wb") as handle:
                Image.fromarray(array).save(handle, format="PNG" if name.lower().endswith(".png") else "JPEG")
            size = (array.shape[1], array.shape[0])
        if width is not None and (width, height) != size:
            raise InputError(f"write_scene: {name} is {size[0]}x{size[1]}, other frames are {width}x{height}")
        width, height = size
    sizes = np.tile([width, height], (len(names), 1))
    frame_extras = None
    if depths is not None:
        if depths.shape[1:] != (height, width):
            raise InputError(f"write_scene {folder}: depth maps of {depths.shape[2]}x{depths.shape[1]} for "
                             f"images of {width}x{height}")
        frame_extras = []
        for name, depth in zip(names, depths):
            relative = (Path("depth") / Path(name).with_suffix(".npy")).as_posix()  # depth/ mirrors images/
            with atomic_write(folder / relative, "wb") as handle:
                np.save(handle, depth)
            frame_extras.append({"depth_file_path": relative, "depth_unit_scale_factor": 1.0})
    write_transforms(folder / TRANSFORMS_FILE, c2w, np.repeat(k[None], len(names), 0), sizes,
                     [f"images/{name}" for name in names], frame_extras=frame_extras)
    return folder


def scene_folders(root: str | os.PathLike) -> list[Path]:
    """Scene folders under ``root``: itself if it has transforms.json, else its sub-folders that do."""
    root = Path(root)
    if (root / TRANSFORMS_FILE).is_file():
        return [root]
    return sorted((p.parent for p in root.glob(f"*/{TRANSFORMS_FILE}")), key=lambda p: natural_sort_key(p.name))


def iter_scenes(root: str | os.PathLike, split: str | None = None) -> Iterator[SceneRecord]:
    folder = Path(root) / split if split and (Path(root) / split).is_dir() else Path(root)
    folders = scene_folders(folder)
    if not folders:
        raise InputError(f"no nerfstudio scenes in {folder}: expected transforms.json in it or in its sub-folders")
    for scene in folders:
        yield read_scene(scene)
