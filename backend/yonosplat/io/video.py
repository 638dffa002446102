"""MP4 videos through PyAV, whose wheels carry FFmpeg and its encoders (no system FFmpeg needed).

H.264 (libx264) in yuv420p, the format every player reads; where a PyAV build lacks it,
the next encoder in ENCODERS. yuv420p stores colour at half resolution, so odd widths and
heights are padded by one repeated edge row or column.
"""

from __future__ import annotations

import os
from fractions import Fraction
from typing import Iterable

import numpy as np

from ..errors import InputError

ENCODERS = ("libx264", "libopenh264", "mpeg4")  # most preferred first
INSTALL_HINT = "install PyAV (pip install av, pinned in tools/requirements.txt)"


def video_encoder() -> str:
    """The first of ENCODERS that this PyAV has; InputError when PyAV or every encoder is missing."""
    try:
        import av
    except ImportError:
        raise InputError(f"writing an mp4 video needs PyAV, which is not installed; {INSTALL_HINT}") from None
    for name in ENCODERS:
        try:
            av.codec.Codec(name, "w")
        except Exception:  # PyAV raises its own UnknownCodecError, whose module moved between releases
            continue
        return name
    raise InputError(f"this PyAV {av.__version__} has none of the encoders {', '.join(ENCODERS)}; "
                     f"{INSTALL_HINT}")


def video_size(width: int, height: int) -> tuple[int, int]:
    """The size the video has for frames of ``width`` x ``height`` (rounded up to even)."""
    return width + width % 2, height + height % 2


def check_fps(fps) -> Fraction:
    """The frame rate as a fraction (what the container stores), or InputError."""
    try:
        value = float(fps)
    except (TypeError, ValueError):
        value = float("nan")
    if not 0.1 <= value <= 1000:  # also refuses NaN
        raise InputError(f"--fps {fps!r}: give frames per second between 0.1 and 1000, e.g. 24 or 29.97")
    return Fraction(value).limit_denominator(1001)


def write_mp4(path: str | os.PathLike, frames: Iterable[np.ndarray], fps: float = 24, progress=None) -> int:
    """Encode (H, W, 3) uint8 RGB frames, all of one size, into an mp4 at ``path``; returns the count.

    ``path`` should lie in a staging folder or be a temporary name: a failure leaves a partial file.
    """
    import av

    encoder, rate = video_encoder(), check_fps(fps)
    count, stream = 0, None
    with av.open(os.fspath(path), mode="w", format="mp4") as container:
        for image in frames:
            image = np.ascontiguousarray(image, dtype=np.uint8)
            if stream is None:
                height, width = image.shape[:2]
                stream = container.add_stream(encoder, rate=rate)
                stream.width, stream.height = video_size(width, height)
                stream.pix_fmt = "yuv420p"
                if encoder == "libx264":
                    stream.options = {"crf": "18"}  # visually lossless for renders; the default 23 blurs splats
                else:
                    stream.bit_rate = 8 * stream.width * stream.height * int(np.ceil(float(rate)))
            elif image.shape[:2] != (height, width):
                raise InputError(f"{path}: frame {count} is {image.shape[1]}x{image.shape[0]}, the first was "
                                 f"{width}x{height}; a video's frames share one size")
            padded = np.pad(image, ((0, height % 2), (0, width % 2), (0, 0)), mode="edge")
            frame = av.VideoFrame.from_ndarray(padded, format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
            count += 1
            if progress is not None:
                progress(count)
        if stream is not None:
            for packet in stream.encode():  # the frames the encoder still holds
                container.mux(packet)
    return count
