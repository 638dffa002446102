"""The Python API: `load_model` and `reconstruct`.

    model = load_model()                                  # bundled default model
    model = load_model("re10k_224x224_ctx2to32.ckpt")     # the authors' weights
    recon = reconstruct(model, ["a.jpg", "b.jpg", "c.jpg"])                 # pose-free, uncalibrated
    recon = reconstruct(model, images, intrinsics=K)                         # calibrated
    recon = reconstruct(model, images, intrinsics=K, c2w=poses)              # posed
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path
from typing import Callable, NamedTuple, Protocol, Sequence

import numpy as np
import torch

from .checkpoint import load_checkpoint
from .core import Cameras
from .errors import InputError, stop_if_cancelled
from .core.geometry import check_rigid, normalize_poses
from .io.images import load_images
from .model import YoNoSplat, get_preset, to_world
from .model.inputs import PreparedViews, prepare_views
from .model.quantize import is_quantized, quantize_int8
from .options import RANGES
from .precision import auto_dtype, dtype_name, parse_dtype, resolve_device
from .reconstruction import Reconstruction
from .weights import DEFAULT_MODEL, find_official


ProgressFn = Callable[[str, float], None]


class CancelFlag(Protocol):
    def is_set(self) -> bool: ...


def load_model(
    checkpoint: str | Path | None = None,
    device: str | torch.device = "auto",
    preset: str | None = None,
    trust_checkpoint: bool = False,
    dtype: str | torch.dtype | None = "auto",
) -> YoNoSplat:
    """Load a network ready for `reconstruct`.

    checkpoint: a path (our .safetensors + .json, a folder, or an official .ckpt), or
        None: the official re10k weights if downloaded (`yonosplat download-weights`),
        else the small model bundled with the package.
    preset: with no checkpoint, a freshly initialised (seeded, untrained) network of that
        size -- for tests; with an official .ckpt, the layout to build (default official).
    trust_checkpoint: allow full unpickling of .ckpt files (runs code from the file).
    dtype: "auto" (default), "fp32", "bf16" or "int8". bf16 stores the transformers' weights in
        bfloat16 (half the memory; `reconstruct` then always runs in bf16 autocast, the fast
        path on CPUs with AMX or AVX512_BF16 and on GPUs). "auto" picks bf16 exactly there and
        fp32 elsewhere, where bf16 is emulated and several times slower; ``info`` records the
        choice ("dtype") and why ("dtype_reason"). An fp32 model can still run in bf16 through autocast.
        int8 (CPU only) quantises the transformer blocks' Linear layers after loading
        (model/quantize.py); activations stay float32. Such a model is for inference only.

    The returned module has an ``info`` dict: name, trained, source.
    """
    # A bad device or dtype fails before a long checkpoint load.
    target = resolve_device(device)
    asked = dtype_name(dtype)
    if asked == "int8" and target.type != "cpu":
        raise InputError(f"--dtype int8 runs on the CPU only (its kernels are CPU kernels); on {target.type} "
                         "use --dtype bf16 or fp32 (auto picks between them)")
    if checkpoint is not None:
        model, info = load_checkpoint(checkpoint, trust=trust_checkpoint, preset=preset or "official")
    elif preset is not None:
        with torch.random.fork_rng():
            torch.manual_seed(0)
            model = YoNoSplat(get_preset(preset))
        info = {"name": f"{preset} (untrained, random weights)", "trained": False, "source": None}
    elif find_official() is not None:  # downloaded with `yonosplat download-weights`
        model, info = load_checkpoint(find_official())
    elif DEFAULT_MODEL.is_file():
        model, info = load_checkpoint(DEFAULT_MODEL)
    else:
        warnings.warn("no trained default model is bundled; using an UNTRAINED tiny network, whose output is "
                      "meaningless. Pass a checkpoint (see `yonosplat download-weights`).", stacklevel=2)
        return load_model(device=device, preset="tiny", dtype=dtype)
    model.info = info
    model = model.eval().to(target)
    device_type = next(model.parameters()).device.type
    weights_dtype = parse_dtype(dtype, device_type)
    if asked == "auto":
        model.info["dtype_reason"] = auto_dtype(device_type)[1]
    elif weights_dtype == torch.bfloat16 and auto_dtype(device_type)[0] != "bf16":
        warnings.warn(f"bf16 on this {device_type} is emulated (no native bf16 matrix products) and several times "
                      f"slower than fp32; --dtype auto picks fp32 here", stacklevel=2)
        model.info["dtype_reason"] = "asked for; emulated on this hardware"
    else:
        model.info["dtype_reason"] = "asked for"
    model.info["dtype"] = dtype_name(weights_dtype)
    # Counted before quantising: int8 Linear layers keep their weights outside parameters().
    model.info["parameters"] = int(sum(p.numel() for p in model.parameters()))
    if weights_dtype == torch.int8:
        quantize_int8(model)
    elif weights_dtype != torch.float32:
        model.store_matmul_weights(weights_dtype)
    return model


def _progress_hooks(model: YoNoSplat, progress: ProgressFn | None, cancel: CancelFlag | None, start: float, span: float):
    """Report progress and honour cancellation between decoder blocks of the forward pass."""
    blocks = list(model.backbone.decoder)
    handles = []

    def make_hook(index: int):
        def hook(module, args):
            stop_if_cancelled(cancel, "reconstruction")
            if progress is not None:
                progress("running the network", start + span * index / len(blocks))
        return hook

    for i, block in enumerate(blocks):
        handles.append(block.register_forward_pre_hook(make_hook(i)))
    return handles


def reconstruct(
    model: YoNoSplat,
    images: Sequence[str | Path | np.ndarray],
    intrinsics: np.ndarray | Sequence[np.ndarray] | None = None,
    c2w: np.ndarray | Sequence[np.ndarray] | None = None,
    prune_threshold: float = 0.005,
    dtype: str | torch.dtype | None = None,
    progress: ProgressFn | None = None,
    cancel: CancelFlag | None = None,
    names: Sequence[str] | None = None,
    head_chunk: int = 8,
) -> Reconstruction:
    """Images -> a `Reconstruction`: a Gaussian scene with its cameras.

    images: file paths or uint8 HxWx3 arrays, any size (resized and centre-cropped to the
        network's input size; intrinsics are mapped accordingly).
    intrinsics: (V, 3, 3) pixel K of those images (calibrated mode), else the network's
        predicted focal with a centred principal point conditions it.
    c2w: (V, 4, 4) OpenCV camera-to-world poses (posed mode): normalised as in training,
        and the result is mapped back into the caller's frame and scale. Without them the
        predicted poses are used and the scene lives in the first camera's frame.
    prune_threshold: drop Gaussians with opacity below it (0 keeps all, in network order).
    """
    prune_threshold = RANGES["prune_threshold"].check(prune_threshold, "prune_threshold")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    report = progress or (lambda stage, fraction: None)
    report("loading images", 0.0)
    inputs = _network_inputs(model, images, intrinsics, c2w, names)
    timings["load_s"] = time.perf_counter() - t0
    stop_if_cancelled(cancel, "reconstruction")

    if dtype is not None and dtype_name(dtype) == "auto":
        dtype = None  # load_model chose for this machine: its weights' dtype decides
    autocast = _autocast_dtype(model, dtype)
    device = next(model.parameters()).device
    out, timings["network_s"] = _run_network(model, device, inputs.prepared, autocast, head_chunk, progress, cancel)
    stop_if_cancelled(cancel, "reconstruction")
    report("building the scene", 0.92)

    gaussians, to_caller, view_c2w = _world_gaussians(out, inputs, device)
    result = _to_reconstruction(gaussians, to_caller, out, inputs.prepared, view_c2w, inputs.names)
    result.poses_given = inputs.poses is not None
    result.intrinsics_given = intrinsics is not None
    if prune_threshold > 0:
        result = result.subset(result.scene.opacities >= prune_threshold)
    timings["total_s"] = time.perf_counter() - t0
    result.info = _reconstruction_info(model, device, autocast, inputs, result, int(out.opacities.numel()),
                                       prune_threshold, timings)
    report("done", 1.0)
    return result


class _ReconstructInputs(NamedTuple):
    """What `reconstruct` hands the network, checked: the views at its input size and the caller's poses."""

    names: list[str]
    prepared: PreparedViews
    size_warnings: list[str]
    poses: np.ndarray | None  # the caller's c2w (float64), or None (pose-free)
    normalized: torch.Tensor | None  # those poses normalised as in training
    pose_scale: float  # the scale that normalisation divided by


def _network_inputs(model: YoNoSplat, images, intrinsics, c2w, names: Sequence[str] | None) -> _ReconstructInputs:
    """Load and check the images, their intrinsics and poses: every input error before the network runs."""
    arrays, loaded_names = _load(images)
    names = list(names) if names is not None else loaded_names
    if len(arrays) == 0:
        raise InputError("no images given")
    height, width = model.cfg.image_size
    size_warnings = check_image_sizes(arrays, names, model.cfg.patch_size, (height, width))
    prepared = prepare_views(arrays, size=(width, height), intrinsics=intrinsics, names=names)
    poses, normalized, pose_scale = _validate_poses(c2w, len(arrays))
    return _ReconstructInputs(names, prepared, size_warnings, poses, normalized, pose_scale)


def _run_network(model: YoNoSplat, device: torch.device, prepared: PreparedViews, autocast: torch.dtype,
                 head_chunk: int, progress: ProgressFn | None, cancel: CancelFlag | None):
    """One forward pass over all views, reporting progress between decoder blocks: (its output, seconds)."""
    pixels = torch.from_numpy(prepared.pixels)[None].to(device)
    K_norm = prepared.normalized_model_intrinsics()
    K_tensor = None if K_norm is None else torch.from_numpy(K_norm).float()[None].to(device)

    started = time.perf_counter()
    hooks = _progress_hooks(model, progress, cancel, 0.05, 0.85)
    try:
        with torch.no_grad():
            out = model(pixels, K_tensor, autocast_dtype=None if autocast == torch.float32 else autocast,
                        head_chunk=head_chunk)
    finally:
        for handle in hooks:
            handle.remove()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return out, time.perf_counter() - started


def _world_gaussians(out, inputs: _ReconstructInputs, device: torch.device):
    """(Gaussians in the network's world frame, the similarity from it to the caller's frame, the
    views' c2w in the caller's frame): the caller's poses when given, else the predicted ones."""
    if inputs.poses is not None:
        gaussians = to_world(out, inputs.normalized.float()[None].to(device))
        scale = inputs.pose_scale
        to_caller = inputs.poses[0].astype(np.float64) @ np.diag([scale, scale, scale, 1.0])
        return gaussians, to_caller, inputs.poses.astype(np.float32)
    gaussians = to_world(out, out.c2w)
    return gaussians, np.eye(4), out.c2w[0].double().cpu().numpy().astype(np.float32)


def _reconstruction_info(model: YoNoSplat, device: torch.device, autocast: torch.dtype, inputs: _ReconstructInputs,
                         result: Reconstruction, before_pruning: int, prune_threshold: float,
                         timings: dict[str, float]) -> dict:
    """The report of a reconstruction (its ``info``): model, device, dtype, counts, timings, warnings."""
    info = getattr(model, "info", {})
    return {
        "model": info.get("name", model.cfg.name),
        "model_trained": bool(info.get("trained", False)),
        "preset": model.cfg.name,
        "device": str(device),
        "dtype": "int8" if is_quantized(model) else str(autocast).replace("torch.", ""),
        "dtype_reason": info.get("dtype_reason", "asked for"),
        "views": inputs.prepared.num_views,
        "gaussians": result.num_gaussians,
        "gaussians_before_pruning": before_pruning,
        "prune_threshold": prune_threshold,
        "timings": timings,
        "warnings": inputs.size_warnings,
    }


def _autocast_dtype(model: YoNoSplat, dtype: str | torch.dtype | None) -> torch.dtype:
    """The dtype the forward pass runs in for a `reconstruct(dtype=...)` request.

    A model loaded with bf16 weights runs in bf16 only; one loaded as int8 runs its int8
    layers with float32 activations only; an fp32 model runs in fp32 or bf16 autocast."""
    if is_quantized(model):
        if dtype is not None and dtype_name(dtype) != "int8":
            raise InputError(f"this model was loaded as int8 and cannot run in {dtype_name(dtype)}; "
                             f"load it again with dtype={dtype_name(dtype)!r}")
        return torch.float32
    if dtype is not None and dtype_name(dtype) == "int8":
        raise InputError("int8 is chosen when the model is loaded: load_model(..., dtype='int8') "
                         "(--dtype int8 on the command line)")
    return model.inference_dtype(None if dtype is None else parse_dtype(dtype)) or torch.float32


def check_image_sizes(arrays: Sequence[np.ndarray], names: Sequence[str], patch_size: int,
                      model_size: tuple[int, int]) -> list[str]:
    """Reject images smaller than one network patch; warn about ones far below the input size.

    Smaller than a patch there is not one pixel of content per token, so the result
    would be noise: an error. Up to 4x below the network's input size the images are
    upscaled and blurry, which still reconstructs, only poorly: a warning.
    """
    warnings = []
    for array, name in zip(arrays, names):
        height, width = array.shape[:2]
        if min(height, width) < patch_size:
            raise InputError(f"{name}: the image is {width}x{height} pixels, smaller than the network's "
                             f"{patch_size}-pixel patch; use images of at least {model_size[1]}x{model_size[0]}")
        if width * 4 <= model_size[1] and height * 4 <= model_size[0]:
            warnings.append(f"{name}: {width}x{height} pixels is far below the network's input size "
                            f"{model_size[1]}x{model_size[0]}; it is upscaled and the result will be blurry")
    return warnings


def _load(images: Sequence[str | Path | np.ndarray]) -> tuple[list[np.ndarray], list[str]]:
    if isinstance(images, np.ndarray) and images.ndim == 4:
        images = list(images)
    if isinstance(images, (str, Path)):
        raise InputError(f"images must be a list of paths or arrays; got the single path {images!s}, "
                         "wrap it in a list or use yonosplat.io.images.collect_inputs for folders and videos")
    if all(isinstance(i, np.ndarray) for i in images):
        return list(images), [f"array {i}" for i in range(len(images))]
    if any(isinstance(i, np.ndarray) for i in images):
        raise InputError("mix of arrays and paths in images; give all paths or all arrays")
    return load_images(list(images))


def _validate_poses(c2w, views: int) -> tuple[np.ndarray | None, torch.Tensor | None, float]:
    """(the caller's poses, the poses normalised as in training, their scale), checked
    before the network runs; (None, None, 1.0) without poses."""
    if c2w is None:
        return None, None, 1.0
    poses = np.asarray(c2w, dtype=np.float64)
    if poses.shape != (views, 4, 4):
        raise InputError(f"c2w has shape {poses.shape}; give one 4x4 camera-to-world matrix per image ({views}, 4, 4)")
    check_rigid(poses, what="c2w pose")
    if views == 1:  # a single camera has no baseline to normalise by
        return poses, torch.eye(4, dtype=torch.float64)[None], 1.0
    normalized, scale = normalize_poses(torch.from_numpy(poses))
    return poses, normalized, float(scale)


def _to_reconstruction(gaussians, to_caller: np.ndarray, out, prepared, c2w: np.ndarray,
                       names: list[str]) -> Reconstruction:
    """Tensors (batch 1) -> numpy, moved by a similarity transform into the caller's frame; ``c2w``
    are the cameras already in that frame, ``names`` one per view."""
    scene = gaussians[0].to_numpy().transformed(to_caller)
    views, pixels = out.local_means.shape[1:3]
    width, height = prepared.model_size
    focal_model = out.focal[0].double().cpu().numpy() * [width, height]
    model_K = prepared.model_intrinsics
    if model_K is None:  # the K that conditioned the network: predicted focal, centred principal point
        model_K = out.intrinsics_used[0].double().cpu().numpy() * np.array([[width], [height], [1.0]])
    original_K = np.stack([prepared.k_to_original(model_K[i], i) for i in range(views)])
    focal_original = np.stack([[focal_model[i, 0] / c.scale_x, focal_model[i, 1] / c.scale_y]
                               for i, c in enumerate(prepared.crops)])
    return Reconstruction(
        scene=scene,
        cameras=Cameras(c2w, original_K.astype(np.float32), prepared.image_sizes.astype(np.int32), list(names)),
        view_index=np.repeat(np.arange(views, dtype=np.int32), pixels),
        predicted_focal=focal_original.astype(np.float32),
        model_intrinsics=model_K.astype(np.float32),
        model_size=(width, height),
        images=prepared.crops_uint8,
    )
