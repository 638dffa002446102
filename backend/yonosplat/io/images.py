"""Image and video input: find the inputs and decode them to RGB.

Two steps, each usable on its own:

    sources = collect_inputs(["photos/", "clip.mp4"], views=8)   # what to read, in order
    arrays, names = load_images(sources)                          # uint8 HxWx3 RGB each

Only numpy, OpenCV and Pillow are used (no torch), so the Blender add-on can import this.
Cropping for the network is yonosplat.model.inputs.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from yonosplat.errors import InputError

from .sequence import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS, evenly_spaced, images_in_folder
from .checks import system_read_error

DEFAULT_VIDEO_FRAMES = 8

_SUPPORTED_TEXT = (
    "supported images: " + " ".join(IMAGE_EXTENSIONS) + "; supported videos: " + " ".join(VIDEO_EXTENSIONS)
)


# --------------------------------------------------------------------------- sources


@dataclass(frozen=True)
class ImageSource:
    """One input view: an image file, or one frame of a video file."""

    path: Path
    frame_index: int | None = None  # None for an image file

    @property
    def is_video_frame(self) -> bool:
        return self.frame_index is not None

    @property
    def name(self) -> str:
        """What the user sees and what transforms.json calls this view."""
        if self.frame_index is None:
            return self.path.name
        return f"{self.path.name}#frame{self.frame_index:04d}"

    def load(self) -> np.ndarray:
        """The view as uint8 HxWx3 RGB; InputError naming the file if it cannot be read."""
        if self.frame_index is None:
            return load_image(self.path)
        return read_video_frames(self.path, [self.frame_index])[0]


def collect_inputs(inputs: Sequence[str | Path], views: int | None = None) -> list[ImageSource]:
    """Turn files, folders and videos into an ordered list of views.

    - an image file is one view;
    - a folder contributes its image files (not sub-folders, videos or hidden files), in
      natural order (img2 before img10);
    - a video contributes ``views`` frames (default 8) sampled uniformly over its length.

    If ``views`` is given and more views were found, ``views`` of them are kept, evenly
    spaced and in order. Raises InputError for missing paths, unknown file types, videos
    that cannot be decoded, and when nothing was found.
    """
    if isinstance(inputs, (str, Path)):
        inputs = [inputs]
    if views is not None and (not isinstance(views, (int, np.integer)) or views < 1):
        raise InputError(f"views must be a whole number of at least 1, got {views!r}")
    if not inputs:
        raise InputError("no inputs given: pass image files, folders of images or a video")

    sources: list[ImageSource] = []
    for item in inputs:
        path = Path(item).expanduser()
        if not path.exists():
            if path.is_symlink():  # exists() follows the link: a loop or a dangling link
                raise InputError(f"input {path} is a symbolic link that leads to nothing (a loop or a missing "
                                 "target); pass the file or folder itself")
            raise InputError(f"input not found: {path}; check the path")
        if path.is_dir():
            sources.extend(ImageSource(p) for p in images_in_folder(path))
        elif not path.is_file():  # reading a pipe, socket or device would block or never end
            raise InputError(f"input {path} is not a regular file (a pipe, socket or device); pass image files, "
                             "folders of images or a video")
        elif path.suffix.lower() in IMAGE_EXTENSIONS:
            sources.append(ImageSource(path))
        elif path.suffix.lower() in VIDEO_EXTENSIONS:
            frames = video_frame_count(path)
            wanted = views if views is not None else DEFAULT_VIDEO_FRAMES
            sources.extend(ImageSource(path, index) for index in evenly_spaced(frames, wanted))
        else:
            raise InputError(
                f"unknown file type {path.suffix or '(no extension)'!r} of input {path}; {_SUPPORTED_TEXT}"
            )

    if not sources:
        searched = ", ".join(str(Path(item)) for item in inputs)
        videos = [p.name for item in inputs if Path(item).is_dir() for p in sorted(Path(item).iterdir())
                  if p.suffix.lower() in VIDEO_EXTENSIONS]
        if videos:  # folders contribute images only; a video is an input of its own
            raise InputError(f"no images found in {searched}, only the video {videos[0]}; pass the video itself "
                             f"as the input (e.g. {Path(inputs[0]) / videos[0]})")
        raise InputError(f"no images found in {searched}; {_SUPPORTED_TEXT}")
    if views is not None and len(sources) > views:
        sources = [sources[i] for i in evenly_spaced(len(sources), views)]
    return sources


# --------------------------------------------------------------------------- videos


def _open_video(path: Path) -> cv2.VideoCapture:
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        capture.release()
        raise InputError(
            f"cannot decode video {path}: OpenCV/FFmpeg could not open it; "
            "check that the file is complete, or re-encode it (e.g. ffmpeg -i IN -c:v libx264 OUT.mp4)"
        )
    return capture


def video_frame_count(path: str | Path) -> int:
    """Number of frames in a video; InputError naming the file if it cannot be decoded."""
    path = Path(path)
    capture = _open_video(path)
    try:
        reported = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        first_ok, _ = capture.read()
        if not first_ok:
            raise InputError(
                f"cannot decode video {path}: no frame could be read; "
                "re-encode it (e.g. ffmpeg -i IN -c:v libx264 OUT.mp4) or extract frames as images"
            )
        if reported > 0:
            return reported
        # Some containers do not store a frame count: count by decoding.
        count = 1
        while capture.grab():
            count += 1
        return count
    finally:
        capture.release()


def read_video_frames(path: str | Path, indices: Sequence[int]) -> list[np.ndarray]:
    """Decode the frames at ``indices`` (any order) as uint8 HxWx3 RGB, in the order asked.

    Decodes sequentially instead of seeking, because seeking in compressed video can
    land on a nearby keyframe rather than the frame asked for.
    """
    path = Path(path)
    wanted = sorted(set(int(i) for i in indices))
    if not wanted:
        return []
    if wanted[0] < 0:
        raise InputError(f"negative frame index {wanted[0]} for video {path}")
    capture = _open_video(path)
    decoded: dict[int, np.ndarray] = {}
    try:
        position = 0
        for index in wanted:
            while position < index:
                if not capture.grab():
                    break
                position += 1
            ok, frame = capture.read() if position == index else (False, None)
            if not ok or frame is None:
                raise InputError(
                    f"cannot decode frame {index} of video {path}: the video ends or breaks after "
                    f"{position} frames although it reports more; re-encode it "
                    "(e.g. ffmpeg -i IN -c:v libx264 OUT.mp4) or use fewer views (--views)"
                )
            position += 1
            decoded[index] = _to_rgb8(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB) if frame.ndim == 3 else frame, str(path))
    finally:
        capture.release()
    return [decoded[int(i)] for i in indices]


# --------------------------------------------------------------------------- images


def load_image(path: str | Path) -> np.ndarray:
    """Read an image file as uint8 HxWx3 RGB.

    - the EXIF orientation tag is applied (the array is upright as a viewer shows it);
    - grayscale becomes three equal channels;
    - transparency (RGBA, LA, palette transparency) is composited onto a WHITE background,
      since the network has no alpha input and white is how most viewers show it;
    - 16-bit PNG/TIFF are scaled to 8 bits (65535 -> 255); palette images are expanded.

    Raises InputError naming the file when it is missing, corrupt, truncated or not an image.
    """
    path = Path(path)
    try:
        return _decode(path, str(path))
    except FileNotFoundError:
        raise InputError(f"image not found: {path}") from None


def load_image_bytes(data: bytes, name: str = "image") -> np.ndarray:
    """Like ``load_image`` for encoded bytes (e.g. a file sent over a pipe); ``name`` is used in errors."""
    return _decode(io.BytesIO(data), name)


def _decode(file: Path | io.BytesIO, name: str) -> np.ndarray:
    try:
        with Image.open(file) as image:
            image.load()  # decode now, so truncated files fail here, inside the try
            image = ImageOps.exif_transpose(image)
            return _pil_to_rgb8(image, name)
    except FileNotFoundError:
        raise
    except UnidentifiedImageError:
        raise InputError(f"cannot read image {name}: not an image file Pillow can decode; {_SUPPORTED_TEXT}") from None
    except Image.DecompressionBombError as exc:
        raise InputError(f"cannot read image {name}: {exc}; downscale it first") from None
    except (OSError, SyntaxError, ValueError) as exc:
        if isinstance(exc, InputError):
            raise
        denied = system_read_error(name, exc, "an image")
        if denied is not None:
            raise denied from None
        raise InputError(f"cannot read image {name}: the file is corrupt or truncated ({exc})") from None


def _pil_to_rgb8(image: Image.Image, name: str) -> np.ndarray:
    mode = image.mode
    if mode == "P" or mode == "PA":
        # Palette: expand, keeping transparency if the palette has any.
        has_alpha = mode == "PA" or "transparency" in image.info
        image = image.convert("RGBA" if has_alpha else "RGB")
        mode = image.mode
    elif mode in ("L", "RGB") and "transparency" in image.info:
        image = image.convert("RGBA")  # a single transparent colour, as PNG tRNS allows
        mode = image.mode
    if mode in ("RGB", "RGBA", "L", "LA"):
        return _to_rgb8(np.asarray(image), name)
    if mode.startswith("I;16") or mode == "I":
        return _to_rgb8(np.clip(np.asarray(image), 0, 65535).astype(np.uint16), name)
    if mode == "F":
        return _to_rgb8(np.asarray(image, dtype=np.float32), name)
    if mode in ("La", "RGBa"):  # premultiplied alpha: un-premultiply via Pillow
        return _to_rgb8(np.asarray(image.convert("RGBA" if mode == "RGBa" else "LA")), name)
    # 1-bit, CMYK, YCbCr, LAB, HSV: Pillow converts these to RGB correctly.
    return _to_rgb8(np.asarray(image.convert("RGB")), name)


def _to_rgb8(array: np.ndarray, name: str) -> np.ndarray:
    """Any HxW, HxWx1, HxWx2 (gray+alpha), HxWx3 or HxWx4 array -> uint8 HxWx3 RGB.

    uint16 is scaled by 255/65535; float arrays must lie in [0, 1]; alpha is composited
    onto white.
    """
    array = np.asarray(array)
    if array.ndim == 2:
        array = array[:, :, None]
    if array.ndim != 3 or array.shape[2] not in (1, 2, 3, 4):
        raise InputError(f"image {name} has shape {array.shape}; expected HxW, HxWx3 or HxWx4")
    if array.shape[0] < 1 or array.shape[1] < 1:
        raise InputError(f"image {name} is empty ({array.shape[1]}x{array.shape[0]} pixels)")

    if array.dtype == np.uint8:
        values = array.astype(np.float32) / 255.0 if array.shape[2] in (2, 4) else None
    elif array.dtype == np.uint16:
        values = array.astype(np.float32) / 65535.0
    elif array.dtype == bool:
        values = array.astype(np.float32)
    elif np.issubdtype(array.dtype, np.floating):
        values = array.astype(np.float32)
        if not np.all(np.isfinite(values)) or values.min() < 0.0 or values.max() > 1.0:
            raise InputError(f"image {name} holds floating-point values outside [0, 1]; scale it to [0, 1] or uint8")
    else:
        raise InputError(f"image {name} has unsupported pixel type {array.dtype}; use uint8, uint16 or float in [0, 1]")

    if values is None:  # plain uint8 without alpha: no arithmetic needed
        rgb8 = array
    else:
        if values.shape[2] in (2, 4):
            alpha = values[:, :, -1:]
            values = values[:, :, :-1] * alpha + (1.0 - alpha)  # composite onto white
        rgb8 = np.clip(np.round(values * 255.0), 0, 255).astype(np.uint8)
    if rgb8.shape[2] == 1:
        rgb8 = np.repeat(rgb8, 3, axis=2)
    return np.ascontiguousarray(rgb8)


def as_rgb8(array: np.ndarray, name: str = "array") -> np.ndarray:
    """Validate an in-memory image and convert it like ``load_image`` does (no EXIF here)."""
    return _to_rgb8(array, name)


def load_images(sources: Sequence[ImageSource | str | Path]) -> tuple[list[np.ndarray], list[str]]:
    """Load every source; returns (uint8 HxWx3 RGB arrays, display names), in order.

    All sources are tried; if any is unreadable, ONE InputError lists every unreadable
    file, so the user can fix them all at once (readable ones are never silently dropped).
    """
    sources = [s if isinstance(s, ImageSource) else ImageSource(Path(s)) for s in sources]
    if not sources:
        raise InputError(f"no images to load; {_SUPPORTED_TEXT}")
    arrays: list[np.ndarray | None] = [None] * len(sources)
    problems: list[str] = []

    # Frames of one video are decoded in a single pass over the file.
    video_frames: dict[Path, list[int]] = {}
    for position, source in enumerate(sources):
        if source.is_video_frame:
            video_frames.setdefault(source.path, []).append(position)
            continue
        try:
            arrays[position] = load_image(source.path)
        except InputError as exc:
            problems.append(str(exc))
    for path, positions in video_frames.items():
        try:
            frames = read_video_frames(path, [sources[p].frame_index for p in positions])
        except InputError as exc:
            problems.append(str(exc))
            continue
        for p, frame in zip(positions, frames):
            arrays[p] = frame

    if problems:  # one line, as every error: each file's problem, the first ten of them
        shown = " | ".join(problems[:10]) + (f" | and {len(problems) - 10} more" if len(problems) > 10 else "")
        raise InputError(f"{len(problems)} of {len(sources)} inputs could not be read: {shown} | "
                         f"fix or remove these files and try again")
    return [a for a in arrays if a is not None], [s.name for s in sources]
