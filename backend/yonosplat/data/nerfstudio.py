"""nerfstudio / DL3DV scene folders as training data.

One scene = a folder with ``transforms.json`` and its images (usually ``images/``):

    {"fl_x", "fl_y", "cx", "cy", "w", "h": pixels of the full-size images (shared),
     "frames": [{"file_path": "images/frame_00001.png",
                 "transform_matrix": 4x4 camera-to-world in OpenGL axes}, ...]}

Frames may override any intrinsic (nerfstudio allows per-frame cameras). Lens
distortion coefficients (k1, k2, p1, p2), when present, are ignored: DL3DV's are zero
after its undistortion step. Frames are ordered by natural sort of their file names,
which is the capture order for DL3DV and for ``ns-process-data`` output.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
from PIL import Image

from ..errors import InputError
from ..io.atomic import atomic_write
from ..io.images import load_image as load_image_file
from ..io.images import natural_sort_key
from .scenes import SceneRecord, normalized_k

TRANSFORMS_FILE = "transforms.json"
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])  # flips camera y and z; its own inverse
_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h")


def read_scene(folder: str | os.PathLike, key: str | None = None) -> SceneRecord:
    """Read one scene folder (or a transforms.json path) into a SceneRecord."""
    path = Path(folder)
    if path.is_dir():
        path = path / TRANSFORMS_FILE
    folder = path.parent
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path} does not exist; a nerfstudio scene folder needs transforms.json") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path} is not valid JSON ({exc})") from exc
    frames = meta.get("frames") if isinstance(meta, dict) else None
    if not isinstance(frames, list) or not frames:
        raise InputError(f"{path} has no \"frames\" list; it is not a nerfstudio transforms.json")

    entries = []
    for i, frame in enumerate(frames):
        if not isinstance(frame, dict) or "file_path" not in frame or "transform_matrix" not in frame:
            raise InputError(f"{path}: frame {i} needs \"file_path\" and \"transform_matrix\"")
        image_path = _resolve_image(folder, str(frame["file_path"]))
        c2w_gl = np.asarray(frame["transform_matrix"], dtype=np.float64)
        if c2w_gl.shape == (3, 4):
            c2w_gl = np.vstack([c2w_gl, [0, 0, 0, 1]])
        if c2w_gl.shape != (4, 4) or not np.isfinite(c2w_gl).all():
            raise InputError(f"{path}: frame {i} transform_matrix must be a finite 4x4 matrix")
        entries.append((natural_sort_key(str(frame["file_path"])), image_path, c2w_gl, _intrinsics(meta, frame, image_path, path, i)))
    entries.sort(key=lambda e: e[0])
    paths = [e[1] for e in entries]
    c2w = np.stack([e[2] for e in entries]) @ OPENGL_TO_OPENCV
    k = np.stack([e[3] for e in entries])
    return SceneRecord(
        key=key or folder.name, c2w=c2w, intrinsics=k, timestamps=np.arange(len(paths), dtype=np.int64),
        load_image=lambda i: load_image_file(paths[i]), source=str(folder),
    )


def _resolve_image(folder: Path, file_path: str) -> Path:
    candidate = folder / file_path
    if candidate.is_file():
        return candidate
    for ext in (".png", ".jpg", ".jpeg"):  # Blender-NeRF style paths omit the extension
        if candidate.with_name(candidate.name + ext).is_file():
            return candidate.with_name(candidate.name + ext)
    raise InputError(f"{folder / TRANSFORMS_FILE} lists {file_path}, which is not in {folder}")


def _intrinsics(meta: dict, frame: dict, image_path: Path, where: Path, i: int) -> np.ndarray:
    """Normalised K of one frame: per-frame values override the shared ones."""
    values = {name: frame.get(name, meta.get(name)) for name in _INTRINSIC_KEYS}
    if values["w"] is None or values["h"] is None:
        with Image.open(image_path) as image:  # reads the header only
            values["w"], values["h"] = image.size
    width, height = float(values["w"]), float(values["h"])
    if values["fl_x"] is None:
        angle = frame.get("camera_angle_x", meta.get("camera_angle_x"))  # Blender-NeRF synthetic layout
        if angle is None:
            raise InputError(f"{where}: frame {i} has no focal length (fl_x or camera_angle_x)")
        values["fl_x"] = 0.5 * width / np.tan(0.5 * float(angle))
    fx = float(values["fl_x"])
    fy = float(values["fl_y"]) if values["fl_y"] is not None else fx
    cx = float(values["cx"]) if values["cx"] is not None else width / 2
    cy = float(values["cy"]) if values["cy"] is not None else height / 2
    if min(fx, fy, width, height) <= 0:
        raise InputError(f"{where}: frame {i} has a non-positive focal length or image size")
    return normalized_k(fx, fy, cx, cy, width, height)


def write_scene(folder: str | os.PathLike, images: Sequence, c2w: np.ndarray, k_pixels: np.ndarray,
                image_names: Sequence[str] | None = None) -> Path:
    """Write a scene folder: ``images/`` plus transforms.json (shared intrinsics, OpenGL c2w).

    ``images`` are uint8 (H, W, 3) arrays or encoded PNG/JPEG bytes (written as they are).
    ``k_pixels`` is one (3, 3) pixel K shared by all frames. Every file is written atomically.
    """
    folder = Path(folder)
    k = np.asarray(k_pixels, dtype=np.float64)
    c2w = np.asarray(c2w, dtype=np.float64)
    if k.shape != (3, 3) or c2w.ndim != 3 or c2w.shape[1:] != (4, 4) or len(images) != c2w.shape[0]:
        raise InputError(f"write_scene: need one K (3, 3) and (F, 4, 4) poses for F images, got K {k.shape}, "
                         f"poses {c2w.shape} and {len(images)} images")
    names = list(image_names) if image_names is not None else [f"frame_{i:05d}.png" for i in range(len(images))]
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
    meta = {
        "camera_model": "OPENCV",
        "fl_x": float(k[0, 0]), "fl_y": float(k[1, 1]), "cx": float(k[0, 2]), "cy": float(k[1, 2]),
        "w": int(width), "h": int(height),
        "frames": [{"file_path": f"images/{name}", "transform_matrix": (pose @ OPENGL_TO_OPENCV).tolist()}
                   for name, pose in zip(names, c2w)],
    }
    with atomic_write(folder / TRANSFORMS_FILE, "w") as handle:
        json.dump(meta, handle, indent=1)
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
