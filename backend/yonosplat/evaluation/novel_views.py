"""The evaluation loop: RE10K-style chunks + an evaluation index -> metrics.json, table.md.

Per scene: the network reconstructs the context views, every target view is rendered
and compared with its image (PSNR, SSIM, LPIPS at the network's input resolution, both
images cropped the same way), and in pose-free mode the predicted context poses are
scored against the ground truth.

Frames:
  * given poses: the reconstruction lives in the dataset's frame, so targets are
    rendered at their ground-truth poses directly (a similarity change of frame does not
    change a rendering).
  * pose-free: the scene is in the frame of context view 0 at the network's scale. Each
    target starts from its ground-truth pose normalised like the context (relative to
    view 0, translations divided by the context baseline) -- optionally rescaled to the
    predicted baseline -- and is then aligned photometrically (`align_target_poses`).

As in the official test code, targets are rendered with the dataset's intrinsics also
when the network predicted its own for the context views, and the alignment loss is the
training loss: MSE + 0.05 LPIPS (MSE alone when the LPIPS weights are missing; the
setting actually used is recorded in metrics.json).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import Cancelled, InputError
from ..core.arrays import to_uint8
from ..core.geometry import max_pairwise_distance, normalize_poses
from ..io.atomic import atomic_write
from ..precision import dtype_name, resolve_device
from ..refine import Progress, post_optimize, render_at, scene_tensors
from . import pose as pose_metrics
from .align import align_target_poses
from .lpips import LPIPSStatus, load_lpips
from .metrics import finite_or_none, psnr, ssim

METRICS_FILE = "metrics.json"
# Near and far planes in the dataset's units (RE10K convention of pixelSplat and its successors).
DATASET_DEPTH_RANGE = (0.1, 100.0)
TABLE_FILE = "table.md"


@dataclass
class EvalSettings:
    pose_free: bool = True
    given_intrinsics: bool = True
    align_steps: int = 100
    align_lr: float = 0.005
    align_lpips_weight: float | None = None  # None: 0.05 when LPIPS is available, else 0
    rescale_targets: bool = False
    post_opt_steps: int = 0
    pose_protocol: str = "noposplat"
    save_images: bool = False
    limit: int | None = None
    dtype: str | None = None
    split: str = "test"

    def describe(self) -> str:
        parts = ["pose-free" if self.pose_free else "given poses",
                 "given intrinsics" if self.given_intrinsics else "predicted intrinsics"]
        if self.pose_free:
            parts.append(f"target alignment {self.align_steps} steps")
            if self.rescale_targets:
                parts.append("targets at predicted scale")
        if self.post_opt_steps:
            parts.append(f"post-opt {self.post_opt_steps} steps")
        return ", ".join(parts)


class SceneSource:
    """Finds scenes by key in a folder of chunks, keeping the chunk last read in memory."""

    def __init__(self, root: str | Path, split: str = "test"):
        from ..data import re10k

        self._re10k = re10k
        self.folder = re10k.split_folder(root, split)
        if not self.folder.is_dir():
            raise InputError(f"--data {root}: no such folder")
        if (self.folder / re10k.INDEX_FILE).is_file():
            self.chunk_of = {k: self.folder / v for k, v in re10k.read_index(self.folder).items()}
        else:  # no index.json: look inside every chunk once
            self.chunk_of = {}
            for chunk in re10k.chunk_files(self.folder):
                for example in re10k.read_chunk(chunk):
                    self.chunk_of[example["key"]] = chunk
        if not self.chunk_of:
            raise InputError(f"--data {root}: no RE10K chunks (*.torch) with scenes in {self.folder}")
        self._cached: tuple[Path, dict] | None = None

    def record(self, key: str):
        chunk = self.chunk_of[key]
        if self._cached is None or self._cached[0] != chunk:
            self._cached = (chunk, {e["key"]: e for e in self._re10k.read_chunk(chunk)})
        example = self._cached[1].get(key)
        if example is None:
            raise InputError(f"scene {key!r} is listed for {chunk.name} in index.json but is not in that chunk")
        return self._re10k.record_from_example(example, str(chunk))


def _pixel_K(normalised: np.ndarray, image: np.ndarray) -> np.ndarray:
    K = np.array(normalised, dtype=np.float64, copy=True)
    K[0] *= image.shape[1]
    K[1] *= image.shape[0]
    return K


def _target_start_poses(gt_context: np.ndarray, gt_targets: np.ndarray,
                        predicted_context: np.ndarray | None = None) -> np.ndarray:
    """Ground-truth target poses normalised like the context; with ``predicted_context``,
    rescaled so the context baseline matches the predicted one."""
    both = torch.from_numpy(np.concatenate([gt_context, gt_targets])).double()
    _, scale = normalize_poses(both[: len(gt_context)])
    scaled = both.clone()
    scaled[:, :3, 3] /= scale
    relative = torch.linalg.inv(scaled[0]) @ scaled
    if predicted_context is None:
        return relative[len(gt_context):].numpy()
    predicted_scale = _predicted_scale(predicted_context)
    relative[:, :3, 3] *= predicted_scale
    return relative[len(gt_context):].numpy()


def _predicted_scale(predicted_context: np.ndarray) -> float:
    """The predicted context baseline (largest camera distance); 1 when degenerate."""
    scale = float(max_pairwise_distance(torch.from_numpy(predicted_context).double()))
    return scale if math.isfinite(scale) and scale > 1e-8 else 1.0


def _scene_depth_range(settings: EvalSettings, gt_context: np.ndarray, predicted_context: np.ndarray):
    """The dataset's near/far planes in the frame the scene is rendered in."""
    if not settings.pose_free:
        return DATASET_DEPTH_RANGE
    _, scale = normalize_poses(torch.from_numpy(gt_context).double())
    factor = 1.0 / float(scale)
    if settings.rescale_targets:
        factor *= _predicted_scale(predicted_context)
    return (DATASET_DEPTH_RANGE[0] * factor, DATASET_DEPTH_RANGE[1] * factor)


def _save_png(path: Path, image: np.ndarray) -> None:
    from PIL import Image

    with atomic_write(path) as handle:
        Image.fromarray(image).save(handle, format="PNG")


def evaluate_scene(model, record, context: list[int], targets: list[int], settings: EvalSettings,
                   lpips: LPIPSStatus, device: torch.device, cancel=None, progress: Progress | None = None):
    """Metrics of one scene; returns (entry for metrics.json, rendered targets (T, H, W, 3) uint8)."""
    report = progress or (lambda stage, fraction: None)
    times: dict[str, float] = {}
    start = time.perf_counter()
    _check_scene_frames(record, context, targets, settings)
    context_images, context_K = _scene_views(record, context)
    target_images, target_K = _scene_views(record, targets)
    times["load_s"] = time.perf_counter() - start

    recon = _reconstruct_context(model, record, context, context_images, context_K, settings, cancel, report, times)
    width, height = recon.model_size
    ground_truth, K = _target_ground_truth(target_images, target_K, (width, height), device)
    lpips_weight = _loss_lpips_weight(settings, lpips)

    splats = scene_tensors(recon.scene, device)
    context_c2w = torch.tensor(recon.c2w, dtype=torch.float32, device=device)
    depth_range = _scene_depth_range(settings, record.c2w[context], recon.c2w.astype(np.float64))
    if settings.post_opt_steps > 0:
        splats, context_c2w = _refine_on_context(splats, context_c2w, recon, settings, lpips, lpips_weight,
                                                 depth_range, device, cancel, report, times)

    entry: dict = {"context": list(context), "target_frames": list(targets)}
    if settings.pose_free:
        predicted = context_c2w.cpu().double().numpy() if settings.rescale_targets else None
        start_poses = torch.from_numpy(
            _target_start_poses(record.c2w[context], record.c2w[targets], predicted)
        ).float().to(device)
        target_c2w = _align_targets(splats, start_poses, K, ground_truth, settings, lpips, lpips_weight,
                                    depth_range, cancel, report, times)
        errors = pose_metrics.pose_errors(context_c2w.cpu().double().numpy(), record.c2w[context],
                                          settings.pose_protocol)
        entry["pose_errors"] = {name: [float(v) for v in values] for name, values in errors.items()}
    else:
        target_c2w = torch.from_numpy(record.c2w[targets]).float().to(device)

    if cancel is not None and cancel.is_set():
        raise Cancelled("evaluation cancelled")
    rendered, entry["targets"] = _score_targets(splats, target_c2w, K, (width, height), depth_range, ground_truth,
                                                targets, lpips, times)
    entry["gaussians"] = recon.num_gaussians
    entry["refine_lpips_weight"] = lpips_weight
    entry["depth_range"] = [float(d) for d in depth_range]
    times["total_s"] = time.perf_counter() - start
    entry["times"] = times
    report("scene done", 1.0)
    return entry, to_uint8(rendered)


def _check_scene_frames(record, context: list[int], targets: list[int], settings: EvalSettings) -> None:
    """InputError naming the scene when the index asks for frames it lacks, too few context views,
    or (pose-free) context cameras with no baseline to place the targets by."""
    frames = record.num_frames
    bad = [i for i in context + targets if i >= frames]
    if bad:
        raise InputError(f"scene {record.key!r}: frames {bad} asked for by the index, but it has {frames} frames")
    if len(context) < (2 if settings.pose_free else 1):
        raise InputError(f"scene {record.key!r}: pose-free evaluation needs at least 2 context views, got {len(context)}")
    if settings.pose_free:  # the targets are placed by the context's ground-truth baseline
        try:
            normalize_poses(torch.from_numpy(record.c2w[context]).double())
        except ValueError:
            raise InputError(f"scene {record.key!r}: the context frames {context} have coincident camera centres "
                             "in the dataset; choose context frames further apart in the index") from None


def _scene_views(record, frames: list[int]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The images of ``frames`` and their pixel K."""
    images = record.images(frames)
    return images, [_pixel_K(record.intrinsics[i], image) for i, image in zip(frames, images)]


def _reconstruct_context(model, record, context: list[int], images, K, settings: EvalSettings, cancel, report,
                         times: dict[str, float]):
    """The network's reconstruction of the context views (with their poses and intrinsics as the
    settings give them); records network_s and reconstruct_s in ``times``."""
    from ..api import reconstruct

    t = time.perf_counter()
    recon = reconstruct(model, images, intrinsics=K if settings.given_intrinsics else None,
                        c2w=None if settings.pose_free else record.c2w[context], dtype=settings.dtype,
                        cancel=cancel, progress=lambda s, f: report(s, 0.5 * f))
    times["network_s"] = recon.info.get("timings", {}).get("network_s", time.perf_counter() - t)
    times["reconstruct_s"] = time.perf_counter() - t
    return recon


def _target_ground_truth(images, K, size: tuple[int, int], device: torch.device):
    """The target images cropped as the network's input, (T, 3, H, W), and their pixel K in that crop."""
    from ..model.inputs import prepare_views

    prepared = prepare_views(images, size=size, intrinsics=K)
    return (torch.from_numpy(prepared.pixels).to(device),
            torch.from_numpy(prepared.model_intrinsics).float().to(device))


def _loss_lpips_weight(settings: EvalSettings, lpips: LPIPSStatus) -> float:
    """The LPIPS weight of post-optimisation's and alignment's loss: as set, else 0.05 with the
    LPIPS weights and 0 (MSE alone) without them."""
    if settings.align_lpips_weight is not None:
        return settings.align_lpips_weight
    return 0.05 if lpips.model is not None else 0.0


def _refine_on_context(splats, context_c2w: torch.Tensor, recon, settings: EvalSettings, lpips: LPIPSStatus,
                       lpips_weight: float, depth_range, device: torch.device, cancel, report,
                       times: dict[str, float]):
    """Post-optimise the Gaussians and context poses on the context images: (splats, context c2w);
    records post_opt_s in ``times``."""
    scale = float(max_pairwise_distance(context_c2w)) if len(context_c2w) > 1 else 1.0
    optimised = post_optimize(splats, context_c2w, torch.from_numpy(recon.model_intrinsics).float().to(device),
                              recon.images, steps=settings.post_opt_steps, scene_scale=max(scale, 1e-6),
                              lpips_weight=lpips_weight, lpips_model=lpips.model, depth_range=depth_range,
                              cancel=cancel, progress=lambda s, f: report(s, 0.5 + 0.2 * f))
    times["post_opt_s"] = optimised.seconds
    return optimised.splats, optimised.c2w


def _align_targets(splats, start_poses: torch.Tensor, K, ground_truth, settings: EvalSettings, lpips: LPIPSStatus,
                   lpips_weight: float, depth_range, cancel, report, times: dict[str, float]) -> torch.Tensor:
    """Pose-free: the target cameras aligned photometrically from ``start_poses`` (unchanged with
    no alignment steps); records align_s in ``times``."""
    if settings.align_steps <= 0:
        return start_poses
    aligned = align_target_poses(splats, start_poses, K, ground_truth.permute(0, 2, 3, 1),
                                 steps=settings.align_steps, lr=settings.align_lr,
                                 lpips_weight=lpips_weight, lpips_model=lpips.model,
                                 depth_range=depth_range,
                                 cancel=cancel,
                                 progress=lambda s, f: report(s, 0.7 + 0.2 * f))
    times["align_s"] = aligned.seconds
    return aligned.c2w


def _score_targets(splats, target_c2w: torch.Tensor, K, size: tuple[int, int], depth_range, ground_truth,
                   targets: list[int], lpips: LPIPSStatus, times: dict[str, float]):
    """Render the targets and score them against their images: (renders (T, H, W, 3) in [0, 1],
    {frame: PSNR, SSIM, LPIPS}); records render_s and metrics_s in ``times``."""
    width, height = size
    t = time.perf_counter()
    with torch.no_grad():
        rendered = render_at(splats, target_c2w, K, width, height, depth_range=depth_range).clamp(0, 1)
    times["render_s"] = time.perf_counter() - t

    t = time.perf_counter()
    prediction = rendered.permute(0, 3, 1, 2)
    with torch.no_grad():
        psnrs = psnr(prediction, ground_truth).tolist()
        ssims = ssim(prediction, ground_truth).tolist()
        lpipss = lpips.model(prediction, ground_truth).tolist() if lpips.model is not None else [None] * len(targets)
    times["metrics_s"] = time.perf_counter() - t
    scores = {
        str(frame): {"psnr": finite_or_none(p), "ssim": finite_or_none(s), "lpips": None if l is None else finite_or_none(l)}
        for frame, p, s, l in zip(targets, psnrs, ssims, lpipss)
    }
    return rendered, scores


def _mean(values) -> float | None:
    numbers = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(numbers)) if numbers else None


def summarise(scenes: dict[str, dict], settings: EvalSettings, lpips: LPIPSStatus) -> dict:
    """Means over scenes (each scene first averaged over its targets, as pixelSplat logs them),
    overall and per context-view count, plus the pose AUC over all pose pairs."""

    def block(entries: list[dict]) -> dict:
        out = {}
        for metric in ("psnr", "ssim", "lpips"):
            out[metric] = _mean(_mean(t[metric] for t in e["targets"].values()) for e in entries)
        if settings.pose_free:
            errors = [err for e in entries for err in e["pose_errors"]["error"]]
            aucs = pose_metrics.pose_auc(errors, settings.pose_protocol)
            out.update({name: finite_or_none(value) for name, value in aucs.items()})
        else:
            out.update({f"auc@{t}": None for t in pose_metrics.THRESHOLDS})
        out["scenes"] = len(entries)
        out["targets"] = sum(len(e["targets"]) for e in entries)
        return out

    entries = list(scenes.values())
    mean = block(entries) if entries else {}
    if entries:
        names = sorted({name for e in entries for name in e["times"]})
        mean["timings"] = {name: _mean(e["times"].get(name) for e in entries) for name in names}
    if lpips.model is None:
        mean["lpips_unavailable"] = lpips.reason
    if not settings.pose_free:
        mean["auc_unavailable"] = "poses were given to the network, so its pose accuracy is not measured"
    by_views: dict[str, list[dict]] = {}
    for e in entries:
        by_views.setdefault(str(len(e["context"])), []).append(e)
    return {"mean": mean, "by_views": {k: block(v) for k, v in sorted(by_views.items(), key=lambda kv: int(kv[0]))}}


def run_evaluation(model, data: str | Path, index: str | Path, out: str | Path, settings: EvalSettings,
                   device: str | torch.device = "cpu", lpips_path: str | None = None, allow_download: bool = False,
                   progress: Progress | None = None, cancel=None) -> dict:
    """Evaluate ``model`` on every scene of ``index`` found in ``data``; writes OUT/metrics.json
    (after every scene, so an interrupted run keeps what it finished) and OUT/table.md."""
    from ..data.re10k import read_eval_index
    from .table import metrics_table

    if settings.pose_protocol not in pose_metrics.PROTOCOLS:
        raise InputError(f"--pose-protocol {settings.pose_protocol!r}: choose one of {', '.join(pose_metrics.PROTOCOLS)}")
    if settings.dtype is not None:
        dtype_name(settings.dtype)  # a bad --dtype fails before the first scene, not in it
    out = Path(out)
    device = resolve_device(device)
    views = read_eval_index(index)
    source = SceneSource(data, settings.split)
    missing = sorted(k for k in views if k not in source.chunk_of)
    keys = sorted((k for k in views if k in source.chunk_of), key=lambda k: (str(source.chunk_of[k]), k))
    if settings.limit is not None:
        keys = keys[: settings.limit]
    if not keys:
        raise InputError(f"none of the {len(views)} scenes of {index} is in {source.folder}; check --data and --index")
    lpips = load_lpips(device, vgg_path=lpips_path, allow_download=allow_download)
    if (settings.align_lpips_weight or 0) > 0 and lpips.model is None:
        raise InputError(f"--align-lpips needs the LPIPS weights, which are unavailable: {lpips.reason}")

    info = getattr(model, "info", {})
    document = {
        "model": info.get("name", getattr(getattr(model, "cfg", None), "name", "model")),
        "settings": asdict(settings) | {"description": settings.describe(), "device": str(device)},
        "missing_scenes": missing,
    }
    scenes: dict[str, dict] = {}
    report = progress or (lambda stage, fraction: None)
    started = time.perf_counter()
    for number, key in enumerate(keys):
        if cancel is not None and cancel.is_set():
            raise Cancelled("evaluation cancelled")

        def scene_progress(stage: str, fraction: float, number=number, key=key) -> None:
            report(f"{key}: {stage}", (number + fraction) / len(keys))

        record = source.record(key)
        entry, rendered = evaluate_scene(model, record, views[key]["context"], views[key]["target"], settings, lpips,
                                         device, cancel=cancel, progress=scene_progress)
        scenes[key] = entry
        if settings.save_images:
            for frame, image in zip(views[key]["target"], rendered):
                _save_png(out / key / f"{frame}.png", image)
        document.update(summarise(scenes, settings, lpips))
        document["scenes"] = scenes
        document["total_s"] = time.perf_counter() - started
        with atomic_write(out / METRICS_FILE, "w") as handle:
            json.dump(document, handle, indent=1)
    with atomic_write(out / TABLE_FILE, "w") as handle:
        handle.write(metrics_table([document]))
    return document
