"""Run one reconstruction, in Blender's own Python or in a worker process, the same way.

``run_reconstruction(request, progress, cancel)`` is the only entry point the operators use. It reads
the inputs, matches known cameras, runs the model and returns plain numpy results. It
never touches bpy, so it can run on a background thread. torch is imported here, lazily,
only in the in-process mode and only when a run starts.

- IN_PROCESS: ``yonosplat.load_model`` + ``yonosplat.reconstruct``; the loaded model is
  cached per (checkpoint, or the default model file it stands for, preset, device) so the
  second run skips loading.
- SUBPROCESS: ``yonosplat.worker.client.WorkerClient(argv)`` started from the
  preferences' worker command (split with shlex, run without a shell).
"""

from __future__ import annotations

import os
import shlex
import threading
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
from yonosplat.errors import InputError, YoNoSplatError
from yonosplat.io.sequence import evenly_spaced, images_in_folder, is_image_name
from yonosplat.weights import default_checkpoint
from yonosplat.worker.client import ProgressCallback  # torch-free: the worker's client

from . import backend_path, scene_cameras


class SetupError(YoNoSplatError, RuntimeError):
    """Blender's Python cannot run the backend as set up (missing packages, a failed install);
    the message says how to fix it."""


@dataclass
class ReconstructionRequest:
    """Everything a run needs, as plain data (safe to hand to another thread)."""

    inputs: list[str]  # image files, folders and/or one video
    views: int | None = None  # sample this many views (None: all images, 8 video frames)
    known_cameras: Sequence[Any] = ()  # objects with .name, .c2w(), .intrinsics(w, h)
    known_cameras_source: str = "the selection"  # named in matching errors: the selection or a camera file
    use_known_poses: bool = False
    use_known_intrinsics: bool = False
    checkpoint: str | None = None  # None: the bundled default model
    preset: str | None = None  # e.g. "tiny" (a seeded random network, for tests)
    device: str = "auto"
    prune_threshold: float = 0.005
    backend_mode: str = "IN_PROCESS"  # or "SUBPROCESS"
    worker_command: str = ""


@dataclass
class ReconstructionOutcome:
    reconstruction: Any  # yonosplat.reconstruction.Reconstruction
    names: list[str]  # one display name per view, input order
    image_paths: list[str | None]  # the file each view came from (None for video frames)
    images: list[np.ndarray] = field(repr=False, default_factory=list)  # full-size uint8 RGB views


_model_cache: dict[tuple, Any] = {}
_model_cache_lock = threading.Lock()


def run_reconstruction(request: ReconstructionRequest, progress: ProgressCallback | None = None,
                       cancel: threading.Event | None = None) -> ReconstructionOutcome:
    """Reconstruct; raises the backend's errors (yonosplat.errors) or SetupError for what the user can fix."""
    backend_path.ensure_backend_importable()
    _check_options(request)
    progress = progress or (lambda stage, fraction: None)
    cancel = cancel or threading.Event()
    if request.backend_mode == "SUBPROCESS":
        outcome = _run_in_worker(request, progress, cancel)
    else:
        outcome = _run_in_process(request, progress, cancel)
    _raise_if_cancelled(cancel)  # a cancel that arrived as the backend finished still counts
    return outcome


def _check_options(request: ReconstructionRequest) -> None:
    """The request's numbers against the ranges the command line and the worker use, named
    as the panel's fields, before any image is read."""
    from yonosplat.options import RANGES

    RANGES["prune_threshold"].check(request.prune_threshold, "Prune Below")
    if request.views is not None:
        RANGES["views"].check(request.views, "Views")


def _raise_if_cancelled(cancel: threading.Event) -> None:
    if cancel.is_set():
        from yonosplat.errors import Cancelled

        raise Cancelled("reconstruction cancelled; nothing was changed")


def _read_views(request: ReconstructionRequest, progress: ProgressCallback):
    from yonosplat.io import images as image_io

    progress("reading images", 0.0)
    sources = image_io.collect_inputs([os.fspath(p) for p in request.inputs], views=request.views)
    arrays, names = image_io.load_images(sources)
    paths = [None if s.is_video_frame else os.fspath(s.path) for s in sources]
    return arrays, names, paths


def _known_poses(request: ReconstructionRequest, names: list[str], arrays: list[np.ndarray]):
    if not (request.use_known_poses or request.use_known_intrinsics):
        return None, None
    matched = scene_cameras.match_cameras(list(request.known_cameras), names, request.known_cameras_source)
    sizes = [(a.shape[1], a.shape[0]) for a in arrays]
    return scene_cameras.poses_and_intrinsics(
        matched, sizes, request.use_known_poses, request.use_known_intrinsics
    )


def load_model_cached(checkpoint: str | None, preset: str | None, device: str):
    """The loaded model for these settings; loads at most one model at a time."""
    import yonosplat

    # No checkpoint: the official weights once downloaded, else the bundled model; keyed by
    # that file, so that a download takes effect on the next run.
    default = None if checkpoint or preset else default_checkpoint()
    key = (checkpoint or None, preset or None, device, str(default), default and default.stat().st_mtime_ns)
    with _model_cache_lock:
        if key not in _model_cache:
            _model_cache.clear()  # one model in memory at a time
            _model_cache[key] = yonosplat.load_model(checkpoint=checkpoint or None, device=device, preset=preset or None)
        return _model_cache[key]


def _run_in_process(request, progress, cancel) -> ReconstructionOutcome:
    missing = backend_path.missing_modules()
    if missing:
        raise SetupError(
            f"the backend needs {', '.join(missing)} in Blender's Python; install them with "
            "Preferences > Add-ons > YoNoSplat > Install dependencies, or use a worker process"
        )
    import yonosplat

    arrays, names, paths = _read_views(request, progress)
    c2w, K = _known_poses(request, names, arrays)
    _raise_if_cancelled(cancel)
    progress("loading model", 0.0)
    model = load_model_cached(request.checkpoint, request.preset, request.device)
    _raise_if_cancelled(cancel)
    recon = yonosplat.reconstruct(
        model, arrays, intrinsics=K, c2w=c2w, prune_threshold=request.prune_threshold,
        progress=progress, cancel=cancel, names=names,
    )
    return ReconstructionOutcome(recon, names, paths, arrays)


_worker_clients: dict[tuple, Any] = {}


def worker_client(argv: list[str], cancel: threading.Event | None = None):
    """A started WorkerClient for this command, kept between runs (the worker keeps its model).

    Setting ``cancel`` abandons a start-up that is still waiting for the worker."""
    from yonosplat.worker.client import WorkerClient

    key = tuple(argv)
    with _model_cache_lock:
        if key not in _worker_clients:
            close_workers()
            _worker_clients[key] = WorkerClient(argv, cancel=cancel)
        return _worker_clients[key]


def close_workers() -> None:
    for client in _worker_clients.values():
        try:
            client.close()
        except Exception:
            pass
    _worker_clients.clear()


def _run_in_worker(request, progress, cancel) -> ReconstructionOutcome:
    argv = shlex.split(request.worker_command)
    if not argv:
        raise InputError("backend mode is 'Worker Process' but the worker command is empty; set it in the preferences")
    if backend_path.missing_modules_for_images():
        # Without Pillow/OpenCV here, image files go to the worker as they are.
        images, names, paths, arrays = _image_files_as_bytes(request)
    else:
        arrays, names, paths = _read_views(request, progress)
        images = [(name, _encode_png(array)) for name, array in zip(names, arrays)]
    c2w, K = _known_poses(request, names, arrays)
    progress("starting worker", 0.0)
    client = worker_client(argv, cancel)
    recon = client.reconstruct(images=images, intrinsics=K, c2w=c2w,
                               options={"prune_threshold": request.prune_threshold},
                               progress=progress, cancel=cancel)
    return ReconstructionOutcome(recon, names, paths, arrays)


def _image_files_as_bytes(request):
    """Image files named by the inputs (folders listed), read as bytes; no decoding needed."""
    if request.use_known_intrinsics:
        raise SetupError("known intrinsics need the image sizes: install Pillow and OpenCV in Blender's Python")
    files = []
    for item in request.inputs:
        if os.path.isdir(item):
            files += [str(path) for path in images_in_folder(item)]  # as the backend lists a folder
        elif is_image_name(item):
            files.append(item)
        else:
            raise InputError(f"cannot read {item} without OpenCV in Blender's Python; use image files or install it")
    if request.views and len(files) > request.views:
        files = [files[i] for i in evenly_spaced(len(files), request.views)]
    if not files:
        raise InputError(f"no images found in {', '.join(request.inputs)}")
    images = []
    for path in files:
        with open(path, "rb") as handle:
            images.append((os.path.basename(path), handle.read()))
    return images, [name for name, _ in images], files, []


def _encode_png(array: np.ndarray) -> bytes:
    import cv2

    ok, data = cv2.imencode(".png", np.ascontiguousarray(array[..., ::-1]))
    if not ok:
        raise InputError(f"could not encode an image of shape {array.shape} as PNG for the worker")
    return data.tobytes()


def test_connection(backend_mode: str, worker_command: str, checkpoint: str | None,
                    preset: str | None, device: str, cancel: threading.Event | None = None) -> dict:
    """What the backend reports: device, torch version, model; raises with a readable message."""
    backend_path.ensure_backend_importable()
    if backend_mode == "SUBPROCESS":
        argv = shlex.split(worker_command)
        if not argv:
            raise InputError("the worker command is empty; set it in the preferences")
        return dict(worker_client(argv, cancel).handshake(cancel=cancel))
    missing = backend_path.missing_modules()
    if missing:
        raise SetupError(f"missing in Blender's Python: {', '.join(missing)}; use 'Install dependencies'")
    import torch

    model = load_model_cached(checkpoint, preset, device)
    parameter = next(model.parameters(), None)
    return {
        "mode": "in process",
        "torch": torch.__version__,
        "device": str(parameter.device) if parameter is not None else device,
        "model": checkpoint or preset or "default",
        "dtype": f"{model.info.get('dtype')} ({model.info.get('dtype_reason')})",
    }


def compare_with_rasterizer(recon, camera_index: int, image: np.ndarray) -> tuple[float, np.ndarray]:
    """PSNR (dB) of ``image`` (H x W x 3 uint8, e.g. a Blender render) against the backend
    rasterizer's picture of ``recon`` through its camera ``camera_index`` at that size, and
    that picture. Needs the in-process backend (torch)."""
    import torch
    from yonosplat.core.arrays import to_uint8
    from yonosplat.evaluation.metrics import psnr
    from yonosplat.render import render

    height, width = image.shape[:2]
    with torch.no_grad():
        reference = to_uint8(render(recon.scene, recon.cameras[camera_index].resized(width, height)).colors[0])
    as_batch = [torch.from_numpy(np.array(x)).permute(2, 0, 1)[None].double() / 255.0
                for x in (image, reference)]
    return float(psnr(*as_batch)[0]), reference
