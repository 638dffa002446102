"""Image and video input: find the inputs, decode them to RGB, and crop them for the network.

Three steps, each usable on its own:

    sources = collect_inputs(["photos/", "clip.mp4"], views=8)   # what to read, in order
    arrays, names = load_images(sources)                          # uint8 HxWx3 RGB each
    views = prepare_views(arrays, size=(224, 224), intrinsics=K)  # network input + K mapping

Only numpy, OpenCV and Pillow are used (no torch), so the Blender add-on can import this.

Pixel coordinate convention (the same as the renderer and the network): pixel (i, j) covers
[i, i+1] x [j, j+1], so its centre is at (i + 0.5, j + 0.5) and K maps camera rays to these
continuous coordinates.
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
            raise InputError(f"input not found: {path}; check the path")
        if path.is_dir():
            sources.extend(ImageSource(p) for p in images_in_folder(path))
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
                    "(e.g. ffmpeg -i IN -c:v libx264 OUT.mp4) or pass fewer --views"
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

    if problems:
        listing = "\n  ".join(problems)
        raise InputError(
            f"{len(problems)} of {len(sources)} inputs could not be read:\n  {listing}\n"
            "fix or remove these files and try again"
        )
    return [a for a in arrays if a is not None], [s.name for s in sources]


# --------------------------------------------------------------------------- network input


@dataclass(frozen=True)
class CropTransform:
    """How one original image became the network input: model_xy = original_xy * scale + offset.

    ``scale`` comes from the resize (slightly different in x and y because the resized size
    is rounded to whole pixels), ``offset`` is minus the centre-crop origin.
    """

    scale_x: float
    scale_y: float
    offset_x: float
    offset_y: float

    @property
    def matrix(self) -> np.ndarray:
        """3x3 matrix S with model_homogeneous = S @ original_homogeneous."""
        return np.array(
            [[self.scale_x, 0.0, self.offset_x], [0.0, self.scale_y, self.offset_y], [0.0, 0.0, 1.0]],
            dtype=np.float64,
        )

    def to_model(self, points_xy: np.ndarray) -> np.ndarray:
        points = np.asarray(points_xy, dtype=np.float64)
        return points * [self.scale_x, self.scale_y] + [self.offset_x, self.offset_y]

    def to_original(self, points_xy: np.ndarray) -> np.ndarray:
        points = np.asarray(points_xy, dtype=np.float64)
        return (points - [self.offset_x, self.offset_y]) / [self.scale_x, self.scale_y]

    def k_to_model(self, k: np.ndarray) -> np.ndarray:
        """Pixel K of the original image -> pixel K of the network input (K' = S K)."""
        return self.matrix @ np.asarray(k, dtype=np.float64)

    def k_to_original(self, k_model: np.ndarray) -> np.ndarray:
        """Pixel K of the network input -> pixel K of the original image (K = S^-1 K')."""
        return np.linalg.solve(self.matrix, np.asarray(k_model, dtype=np.float64))


@dataclass
class PreparedViews:
    """The network input and everything needed to map cameras back to the original images."""

    pixels: np.ndarray  # (V, 3, H, W) float32 in [0, 1]
    crops: list[CropTransform]  # per view: original pixel coords -> model pixel coords
    image_sizes: np.ndarray  # (V, 2) int32, (width, height) of the originals
    model_size: tuple[int, int]  # (width, height) of the network input
    model_intrinsics: np.ndarray | None  # (V, 3, 3) float64 pixel K in the crop; None if not given

    @property
    def num_views(self) -> int:
        return int(self.pixels.shape[0])

    @property
    def crops_uint8(self) -> np.ndarray:
        """(V, H, W, 3) uint8: the network input as images (for previews and reports)."""
        return np.round(self.pixels.transpose(0, 2, 3, 1) * 255.0).astype(np.uint8)

    def k_to_model(self, k: np.ndarray, view: int) -> np.ndarray:
        return self.crops[view].k_to_model(k)

    def k_to_original(self, k_model: np.ndarray, view: int) -> np.ndarray:
        return self.crops[view].k_to_original(k_model)

    def normalized_model_intrinsics(self) -> np.ndarray | None:
        """(V, 3, 3) K of the crop divided by its width (row 0) and height (row 1)."""
        if self.model_intrinsics is None:
            return None
        width, height = self.model_size
        return self.model_intrinsics * np.array([[1.0 / width], [1.0 / height], [1.0]])


def crop_transform(width: int, height: int, target_width: int, target_height: int) -> tuple[CropTransform, tuple[int, int]]:
    """Resize-to-cover then centre-crop: returns the transform and the resized (w, h) before cropping."""
    scale = max(target_width / width, target_height / height)
    resized_w = max(target_width, int(round(width * scale)))
    resized_h = max(target_height, int(round(height * scale)))
    left = (resized_w - target_width) // 2
    top = (resized_h - target_height) // 2
    # The actual per-axis factors of the resize (cv2 maps pixel edges to pixel edges).
    transform = CropTransform(resized_w / width, resized_h / height, -float(left), -float(top))
    return transform, (resized_w, resized_h)


def _cover_and_crop(array: np.ndarray, target_w: int, target_h: int, smooth: bool) -> tuple[CropTransform, np.ndarray]:
    """Resize ``array`` (H, W[, C]) to cover (target_w, target_h) and centre-crop it.

    ``smooth`` picks INTER_AREA to shrink and INTER_CUBIC to enlarge (images); otherwise
    INTER_NEAREST, so that a depth map never blends a foreground and a background depth
    into a surface that is not there."""
    height, width = array.shape[:2]
    transform, (resized_w, resized_h) = crop_transform(width, height, target_w, target_h)
    if (resized_w, resized_h) != (width, height):
        if smooth:
            interpolation = cv2.INTER_AREA if resized_w * resized_h < width * height else cv2.INTER_CUBIC
        else:
            interpolation = cv2.INTER_NEAREST
        array = cv2.resize(array, (resized_w, resized_h), interpolation=interpolation)
    left, top = int(-transform.offset_x), int(-transform.offset_y)
    return transform, array[top : top + target_h, left : left + target_w]


def prepare_depths(depths: Sequence[np.ndarray], size: tuple[int, int] = (224, 224)) -> np.ndarray:
    """(V, H, W) float32 depth maps cropped exactly as `prepare_views` crops their images
    (``size`` = (width, height)); nearest-neighbour resampling, 0 stays "unknown"."""
    target_w, target_h = int(size[0]), int(size[1])
    return np.stack([_cover_and_crop(np.asarray(d, dtype=np.float32), target_w, target_h, smooth=False)[1]
                     for d in depths])


def validate_intrinsics(k: np.ndarray, name: str) -> np.ndarray:
    """A pixel K as float64 3x3, or InputError naming the view and what is wrong."""
    try:
        matrix = np.asarray(k, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"intrinsics of {name} are not numbers; give a 3x3 pixel matrix K") from None
    if matrix.shape != (3, 3):
        raise InputError(f"intrinsics of {name} have shape {matrix.shape}; give a 3x3 pixel matrix K")
    if not np.all(np.isfinite(matrix)):
        raise InputError(f"intrinsics of {name} contain NaN or infinity: {matrix.tolist()}")
    if matrix[0, 0] <= 0 or matrix[1, 1] <= 0:
        raise InputError(
            f"intrinsics of {name} have a non-positive focal length (fx={matrix[0, 0]}, fy={matrix[1, 1]}); "
            "focal lengths are in pixels and must be positive"
        )
    if not np.allclose(matrix[2], [0.0, 0.0, 1.0]) or matrix[1, 0] != 0.0:
        raise InputError(f"intrinsics of {name} are not an upper-triangular K with last row (0, 0, 1): {matrix.tolist()}")
    return matrix


def prepare_views(
    images: Sequence[np.ndarray],
    size: tuple[int, int] = (224, 224),
    intrinsics: Sequence[np.ndarray] | np.ndarray | None = None,
    names: Sequence[str] | None = None,
) -> PreparedViews:
    """Resize each image to cover ``size`` = (width, height), centre-crop it, and map K.

    Shrinking uses cv2.INTER_AREA (averages the source pixels, so no aliasing); enlarging
    uses cv2.INTER_CUBIC (sharper than linear; overshoot is clipped to [0, 255]).
    ``intrinsics``, if given, holds one pixel K per image, for that image's own size, so
    images of different sizes map independently.
    """
    target_w, target_h = int(size[0]), int(size[1])
    if target_w < 1 or target_h < 1:
        raise InputError(f"model input size must be positive, got {size}")
    if len(images) == 0:
        raise InputError("no images given to prepare")
    names = list(names) if names is not None else [f"view {i}" for i in range(len(images))]
    if len(names) != len(images):
        raise InputError(f"{len(names)} names given for {len(images)} images")
    if intrinsics is not None and len(intrinsics) != len(images):
        raise InputError(f"{len(intrinsics)} intrinsics given for {len(images)} images; give one 3x3 K per image")

    pixels = np.empty((len(images), 3, target_h, target_w), dtype=np.float32)
    crops, image_sizes, model_k = [], [], []
    for view, (image, name) in enumerate(zip(images, names)):
        rgb = as_rgb8(image, name)
        height, width = rgb.shape[:2]
        transform, crop = _cover_and_crop(rgb, target_w, target_h, smooth=True)
        pixels[view] = crop.transpose(2, 0, 1).astype(np.float32) / 255.0
        crops.append(transform)
        image_sizes.append((width, height))
        if intrinsics is not None:
            model_k.append(transform.k_to_model(validate_intrinsics(intrinsics[view], name)))

    return PreparedViews(
        pixels=pixels,
        crops=crops,
        image_sizes=np.array(image_sizes, dtype=np.int32),
        model_size=(target_w, target_h),
        model_intrinsics=np.stack(model_k) if intrinsics is not None else None,
    )
