"""Camera files: nerfstudio ``transforms.json`` and COLMAP text models (numpy only).

Inside the project cameras are OpenCV camera-to-world matrices (x right, y down,
z forward) and pixel intrinsics K. nerfstudio stores camera-to-world in OpenGL axes
(y up, z backward): c2w_gl = c2w_cv @ diag(1, -1, -1, 1), and the same matrix converts
back. COLMAP stores world-to-camera: a quaternion qvec (w, x, y, z) and tvec.

`write_camera_files` lays a reconstruction's cameras out as

    OUT/transforms.json            nerfstudio / gsplat / Blender importers
    OUT/colmap/sparse/0/cameras.txt, images.txt, points3D.txt

(the ``sparse/0`` folder is where COLMAP-based trainers such as 3DGS and gsplat's
``simple_trainer`` look; point them at ``OUT/colmap`` with the images in ``OUT/colmap/images``
or pass the image folder explicitly).

`match_frames` pairs known cameras with input images by name, for the CLI's ``--cameras``
and for the Blender add-on's file and scene cameras alike.
"""

from __future__ import annotations

import io
import json
import os
import posixpath
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..core import Cameras
from ..core.geometry import check_rigid, matrix_to_quat, opencv_to_opengl, quat_to_matrix
from ..errors import InputError
from .atomic import atomic_write
from .checks import (check_camera_position, check_image_size, check_pinhole, focal_from_angle, read_input_file,
                     require_finite)


@dataclass
class CameraFrame:
    """One camera read from a file."""

    file_path: str  # image path as written in the file
    c2w: np.ndarray  # (4, 4) float64 camera-to-world, OpenCV axes
    K: np.ndarray  # (3, 3) float64 intrinsics in pixels
    width: int
    height: int
    image_path: Path | None = None  # file_path resolved against the camera file's folder
    depth_path: Path | None = None  # nerfstudio depth_file_path, resolved like image_path
    depth_scale: float = 1e-3  # depth_unit_scale_factor: file values -> scene units (nerfstudio: mm)


def cameras_of(frames: Sequence[CameraFrame]) -> Cameras:
    """The frames of a camera file as one `Cameras`, named by their file paths."""
    return Cameras(np.stack([f.c2w for f in frames]), np.stack([f.K for f in frames]),
                   np.array([[f.width, f.height] for f in frames]), [f.file_path for f in frames])


# ----------------------------------------------------------------------------------------
# nerfstudio transforms.json
# ----------------------------------------------------------------------------------------

def read_transforms(path: str | os.PathLike) -> list[CameraFrame]:
    """Read a nerfstudio/instant-ngp ``transforms.json``.

    Intrinsics (fl_x, fl_y, cx, cy, w, h) may sit at the top level or per frame (a frame's
    own values win); ``camera_angle_x`` is accepted when fl_x is absent. Raises InputError
    naming the file and frame for missing intrinsics or non-finite / non-rigid matrices.
    """
    path = Path(path)
    raw = read_input_file(path, "a nerfstudio transforms.json")
    try:
        meta = json.loads(raw.decode("utf-8"))
    except RecursionError:
        raise InputError(f"{path}: JSON nested too deeply; pass a nerfstudio transforms.json") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not valid JSON ({exc}); pass a nerfstudio transforms.json") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list) or not meta["frames"]:
        raise InputError(f"{path}: no 'frames' list; a transforms.json needs frames with file_path and "
                         "transform_matrix")
    frames = []
    for index, frame in enumerate(meta["frames"]):
        where = f"{path}, frame {index}"
        if not isinstance(frame, dict) or "transform_matrix" not in frame or "file_path" not in frame:
            raise InputError(f"{where}: needs 'file_path' and 'transform_matrix'")
        if not isinstance(frame["file_path"], str) or not frame["file_path"].strip():
            raise InputError(f"{where}: file_path must be the image's path, got {frame['file_path']!r}")
        where = f"{path}, frame {index} ({frame['file_path']})"
        K, width, height = _frame_intrinsics(where, frame, meta)
        try:
            matrix = np.asarray(frame["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"{where}: transform_matrix is not a matrix of numbers") from None
        if matrix.shape == (3, 4):
            matrix = np.vstack([matrix, [0.0, 0.0, 0.0, 1.0]])
        if matrix.shape != (4, 4):
            raise InputError(f"{where}: transform_matrix must be 4x4 (or 3x4), got shape {matrix.shape}")
        check_rigid(matrix, where)
        check_camera_position(where, matrix)
        frames.append(CameraFrame(
            file_path=str(frame["file_path"]),
            c2w=opencv_to_opengl(matrix),
            K=K,
            width=width,
            height=height,
            image_path=(path.parent / str(frame["file_path"])),
            depth_path=(path.parent / str(frame["depth_file_path"])) if frame.get("depth_file_path") else None,
            depth_scale=_depth_scale(where, frame, meta),
        ))
    return frames


def _depth_scale(where: str, frame: dict, meta: dict) -> float:
    """nerfstudio's depth_unit_scale_factor (per frame or shared; default 1e-3: millimetres)."""
    value = frame.get("depth_unit_scale_factor", meta.get("depth_unit_scale_factor", 1e-3))
    try:
        scale = float(value)
    except (TypeError, ValueError):
        scale = float("nan")
    if not np.isfinite(scale) or scale <= 0:
        raise InputError(f"{where}: depth_unit_scale_factor must be a positive number, got {value!r}")
    return scale


def _frame_intrinsics(where: str, frame: dict, meta: dict) -> tuple[np.ndarray, int, int]:
    def get(key):
        value = frame.get(key, meta.get(key))
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{where}: {key} must be a number, got {value!r}")
        return value

    w, h = get("w"), get("h")
    if w is None or h is None:
        raise InputError(f"{where}: image size missing; give positive 'w' and 'h' (pixels) at the top level or per frame")
    width, height = check_image_size(where, w, h)
    fx, fy = get("fl_x"), get("fl_y")
    if fx is None and get("camera_angle_x") is not None:
        fx = focal_from_angle(where, "camera_angle_x", get("camera_angle_x"), width)
    if fy is None and get("camera_angle_y") is not None:
        fy = focal_from_angle(where, "camera_angle_y", get("camera_angle_y"), height)
    if fx is None:
        raise InputError(f"{where}: focal length missing; give 'fl_x' (pixels) or 'camera_angle_x'")
    fy = fx if fy is None else fy
    cx, cy = get("cx"), get("cy")
    cx = width / 2 if cx is None else cx
    cy = height / 2 if cy is None else cy
    check_pinhole(where, fx, fy, cx, cy, width, height)
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)
    return K, width, height


def write_transforms(path: str | os.PathLike, c2w: np.ndarray, Ks: np.ndarray, sizes: np.ndarray,
                     file_paths: list[str], extra: dict | None = None,
                     frame_extras: Sequence[dict] | None = None) -> Path:
    """Write a nerfstudio ``transforms.json`` (atomically).

    c2w (V,4,4) OpenCV camera-to-world; Ks (V,3,3) pixels; sizes (V,2) (width, height);
    file_paths as they should appear (relative to the json's folder). Shared intrinsics go
    to the top level, otherwise each frame carries its own. ``extra`` adds top-level keys,
    ``frame_extras`` (one dict per frame) per-frame keys such as ``depth_file_path``.
    """
    c2w, Ks, sizes = _check_cameras(path, c2w, Ks, sizes, file_paths)
    if frame_extras is not None and len(frame_extras) != len(file_paths):
        raise InputError(f"{path}: {len(frame_extras)} per-frame entries for {len(file_paths)} frames")
    intr = [_intrinsics_dict(K, size) for K, size in zip(Ks, sizes)]
    shared = all(d == intr[0] for d in intr)
    meta: dict = {"camera_model": "PINHOLE"}
    if shared:
        meta.update(intr[0])
    frames = []
    for i, name in enumerate(file_paths):
        frame = {"file_path": str(name), "transform_matrix": opencv_to_opengl(c2w[i]).tolist()}
        if not shared:
            frame.update(intr[i])
        if frame_extras is not None:
            frame.update(frame_extras[i])
        frames.append(frame)
    meta["frames"] = frames
    if extra:
        meta.update(extra)
    with atomic_write(path, "w") as handle:
        json.dump(meta, handle, indent=2)
    return Path(path)


def _intrinsics_dict(K: np.ndarray, size: np.ndarray) -> dict:
    return {"fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
            "w": int(size[0]), "h": int(size[1])}


# ----------------------------------------------------------------------------------------
# COLMAP text
# ----------------------------------------------------------------------------------------

def _number_text(*values) -> str:
    """Shortest exact decimal text of each value (numpy 2's repr would write 'np.float64(...)')."""
    return " ".join(repr(float(value)) for value in values)


def write_colmap_text(folder: str | os.PathLike, c2w: np.ndarray, Ks: np.ndarray, sizes: np.ndarray,
                      image_names: list[str], points: np.ndarray | None = None,
                      colors: np.ndarray | None = None) -> Path:
    """Write cameras.txt (one PINHOLE camera per image), images.txt and points3D.txt.

    points (P,3) world positions with colors (P,3) in [0,1] (e.g. Gaussian centres and
    base colours); points3D.txt is written empty when points is None.
    """
    folder = Path(folder)
    c2w, Ks, sizes = _check_cameras(folder, c2w, Ks, sizes, image_names)
    cam_lines = ["# Camera list with one line of data per camera:",
                 "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]", f"# Number of cameras: {len(Ks)}"]
    img_lines = ["# Image list with two lines of data per image:",
                 "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
                 "#   POINTS2D[] as (X, Y, POINT3D_ID)", f"# Number of images: {len(Ks)}"]
    w2c = np.linalg.inv(c2w)
    qvecs = matrix_to_quat(w2c[:, :3, :3])
    for i, name in enumerate(image_names):
        if "\n" in str(name) or "\r" in str(name) or not str(name).strip():
            raise InputError(f"{folder}: COLMAP image name {name!r} is empty or holds a line break")
        # Names with spaces are written as they are (the name is the rest of the line).
        K, (w, h) = Ks[i], sizes[i]
        cam_lines.append(f"{i + 1} PINHOLE {int(w)} {int(h)} {_number_text(K[0, 0], K[1, 1], K[0, 2], K[1, 2])}")
        q, t = qvecs[i], w2c[i, :3, 3]
        img_lines.append(f"{i + 1} {_number_text(*q, *t)} {i + 1} {name}")
        img_lines.append("")
    with atomic_write(folder / "cameras.txt", "w") as handle:
        handle.write("\n".join(cam_lines) + "\n")
    with atomic_write(folder / "images.txt", "w") as handle:
        handle.write("\n".join(img_lines) + "\n")
    _write_points3d(folder / "points3D.txt", points, colors)
    return folder


def _write_points3d(path: Path, points, colors) -> None:
    header = "# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[]\n"
    if points is None:
        with atomic_write(path, "w") as handle:
            handle.write(header + "# Number of points: 0\n")
        return
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    colors = np.zeros_like(points) if colors is None else np.asarray(colors, dtype=np.float64).reshape(-1, 3)
    if colors.shape != points.shape:
        raise InputError(f"{path}: colors must match points, got {colors.shape} and {points.shape}")
    rgb = np.clip(np.round(colors * 255), 0, 255).astype(np.int64)
    ids = np.arange(1, len(points) + 1)
    table = np.concatenate([ids[:, None].astype(np.float64), points, rgb.astype(np.float64),
                            np.zeros((len(points), 1))], axis=1)
    buffer = io.StringIO()
    buffer.write(header + f"# Number of points: {len(points)}\n")
    np.savetxt(buffer, table, fmt=["%d", "%.7g", "%.7g", "%.7g", "%d", "%d", "%d", "%.1f"])
    with atomic_write(path, "w") as handle:
        handle.write(buffer.getvalue())


def read_colmap_text(folder: str | os.PathLike) -> list[CameraFrame]:
    """Read cameras.txt + images.txt (PINHOLE, SIMPLE_PINHOLE, or the pinhole part of
    SIMPLE_RADIAL/RADIAL/OPENCV, whose distortion is ignored) into frames sorted by name."""
    folder = Path(folder)
    cameras = {}
    for number, words in _data_lines(folder / "cameras.txt"):
        try:
            cam_id, model, w, h = int(words[0]), words[1], int(words[2]), int(words[3])
            params = [float(v) for v in words[4:]]
        except (IndexError, ValueError):
            raise InputError(f"{folder / 'cameras.txt'} line {number}: malformed camera line") from None
        if model in ("PINHOLE", "OPENCV", "FULL_OPENCV") and len(params) >= 4:
            fx, fy, cx, cy = params[:4]
        elif model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") and len(params) >= 3:
            fx, cx, cy = params[:3]
            fy = fx
        else:
            raise InputError(f"{folder / 'cameras.txt'} line {number}: camera model {model} with {len(params)} "
                             "parameters is not supported; undistort the images to PINHOLE first "
                             "(colmap image_undistorter)")
        where = f"{folder / 'cameras.txt'} line {number} (camera {cam_id})"
        w, h = check_image_size(where, w, h)
        check_pinhole(where, fx, fy, cx, cy, w, h, names=("fx", "fy", "cx", "cy"))
        cameras[cam_id] = (np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), w, h)
    frames = []
    lines = list(_data_lines(folder / "images.txt", keep_empty=True))
    for number, words in lines[0::2]:  # every image has a pose line and a 2D-points line
        where = f"{folder / 'images.txt'} line {number}"
        try:
            q = np.array([float(v) for v in words[1:5]])
            t = np.array([float(v) for v in words[5:8]])
            cam_id, name = int(words[8]), " ".join(words[9:])
        except (IndexError, ValueError):
            raise InputError(f"{where}: malformed image line") from None
        if cam_id not in cameras:
            raise InputError(f"{where}: camera {cam_id} is not in cameras.txt")
        if not (np.isfinite(q).all() and np.isfinite(t).all()) or np.linalg.norm(q) < 1e-8:
            raise InputError(f"{where} ({name}): pose has a zero or non-finite quaternion / translation")
        w2c = np.eye(4)
        w2c[:3, :3] = quat_to_matrix(q)
        w2c[:3, 3] = t
        c2w = np.linalg.inv(w2c)
        check_camera_position(f"{where} ({name})", c2w)
        K, w, h = cameras[cam_id]
        frames.append(CameraFrame(name, c2w, K.copy(), w, h, folder.parent.parent / "images" / name))
    return sorted(frames, key=lambda f: f.file_path)


def _data_lines(path: Path, keep_empty: bool = False):
    if not path.exists():
        raise InputError(f"{path}: no such file; a COLMAP text model needs cameras.txt and images.txt")
    try:
        text = read_input_file(path, "a COLMAP text file").decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a COLMAP text file (it is not UTF-8 text); pass the folder of a COLMAP "
                         f"text model (cameras.txt, images.txt), or convert a binary model with "
                         f"'colmap model_converter --output_type TXT'") from None
    for number, line in enumerate(text.splitlines(), start=1):
        if line.startswith("#"):
            continue
        if not line.strip() and not keep_empty:
            continue
        yield number, line.split()


# ----------------------------------------------------------------------------------------
# Both, for a reconstruction
# ----------------------------------------------------------------------------------------

def write_camera_files(out_dir: str | os.PathLike, cameras, scene, image_names: list[str] | None = None
                       ) -> dict[str, Path]:
    """Write ``transforms.json`` and ``colmap/sparse/0/*.txt`` for a reconstruction's `Cameras`
    (c2w with the intrinsics and sizes of the original images) and its `GaussianScene`
    (points3D holds the Gaussian centres with their base colours). image_names are the file
    names the frames refer to (relative to ``out_dir`` for transforms.json); by default the
    cameras' names.
    """
    out_dir = Path(out_dir)
    names = list(cameras.names) if image_names is None else list(image_names)
    transforms = write_transforms(out_dir / "transforms.json", cameras.c2w, cameras.K, cameras.sizes, names)
    colmap = write_colmap_text(out_dir / "colmap" / "sparse" / "0", cameras.c2w, cameras.K, cameras.sizes,
                               [Path(str(n)).name for n in names], scene.means, scene.colors)
    return {"transforms": transforms, "colmap": colmap}


# ----------------------------------------------------------------------------------------
# Matching cameras to images
# ----------------------------------------------------------------------------------------

def match_frames(frame_names: Sequence[str], image_names: Sequence[str], source: str,
                 by_order: bool = False) -> list[int]:
    """The index into ``frame_names`` of each image's camera, in image order.

    An image matches the camera named by its exact relative path, else the one with its
    file name, else the one whose name (with or without extension) is its stem. Two
    cameras at the first level that matches, or one camera for two images, is an
    InputError; so is an image that no camera matches, unless ``by_order`` is set and
    there are as many cameras as images: then they pair up in order. ``source`` (the
    cameras' file, or e.g. "the selection") is named in every error.
    """
    frames = [_name_keys(name) for name in frame_names]
    chosen, unmatched = [], []
    for image in image_names:
        level, hits = _matching_frames(_name_keys(image), frames)
        if len(hits) > 1:
            raise InputError(f"{source}: image {image!r} matches {len(hits)} cameras by {level} "
                             f"({_listed([frame_names[i] for i in hits])}); give each camera its own image name")
        if hits:
            chosen.append(hits[0])
        else:
            unmatched.append(image)
    if unmatched:
        if by_order and len(frame_names) == len(image_names):
            return list(range(len(image_names)))
        raise InputError(
            f"{len(frame_names)} camera(s) in {source} ({_listed(frame_names)}) do not match "
            f"{len(image_names)} image(s) ({_listed([_name_keys(n)[1] for n in image_names])}): no camera for "
            f"{_listed(unmatched)}; name each camera after its image (relative path, file name or stem)"
            + (" or give exactly one camera per image, in the images' order" if by_order else ""))
    owner: dict[int, str] = {}
    for image, index in zip(image_names, chosen):
        if index in owner:
            raise InputError(f"{source}: images {owner[index]!r} and {image!r} both match camera "
                             f"{frame_names[index]!r}; give each image its own camera")
        owner[index] = image
    return chosen


def _matching_frames(image: tuple[str, str, str], frames: list[tuple[str, str, str]]) -> tuple[str, list[int]]:
    """(level, indices of the frames that match ``image`` at the first level where any does)."""
    path, name, stem = image
    for level, matches in (("relative path", lambda f: f[0] == path),
                           ("file name", lambda f: f[1] == name),
                           ("stem", lambda f: stem in (f[1], f[2]))):
        hits = [i for i, frame in enumerate(frames) if matches(frame)]
        if hits:
            return level, hits
    return "", []


def _name_keys(name: str) -> tuple[str, str, str]:
    """(relative path, file name, stem) of an image or camera name, with / as the separator."""
    path = posixpath.normpath(str(name).replace("\\", "/"))
    base = posixpath.basename(path)
    return path, base, posixpath.splitext(base)[0]


def _listed(names: Sequence[str], limit: int = 8) -> str:
    names = [str(n) for n in names]
    return ", ".join(names[:limit]) + (", ..." if len(names) > limit else "")


# ----------------------------------------------------------------------------------------
# Checks
# ----------------------------------------------------------------------------------------

def _check_cameras(where, c2w, Ks, sizes, names):
    c2w = np.asarray(c2w, dtype=np.float64)
    Ks = np.asarray(Ks, dtype=np.float64)
    sizes = np.asarray(sizes)
    v = len(names)
    if c2w.shape != (v, 4, 4) or Ks.shape != (v, 3, 3) or sizes.shape != (v, 2):
        raise InputError(f"{where}: need c2w ({v},4,4), Ks ({v},3,3) and sizes ({v},2) for {v} image names; got "
                         f"{c2w.shape}, {Ks.shape}, {sizes.shape}")
    for i in range(v):
        check_rigid(c2w[i], f"{where}, camera {i} ({names[i]})")
    if not np.isfinite(Ks).all():
        raise InputError(f"{where}: intrinsics contain NaN or infinite values")
    return c2w, Ks, sizes
