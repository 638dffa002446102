"""The training loop behind `yonosplat train`: one process, or one per device under torchrun.

    settings -> model (preset, --init or --resume) -> AdamW -> for each step:
        batch of this rank -> mix-forcing decision -> forward/render/losses (objective.py)
        -> backward (DDP averages gradients) -> clip -> step -> log / validate / save

Files (rank 0 only): RUN/model.safetensors + RUN/config.json, RUN/training_state.pt,
RUN/metrics.jsonl, RUN/loss.png, RUN/val/step_XXXXXX.png, RUN/settings.json, RUN/ddp.json.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterator

import torch

from ..errors import Cancelled, CheckpointError, InputError
from ..io.atomic import atomic_write
from ..model.config import PRESETS
from ..precision import parse_dtype
from . import ddp
from .losses import LossWeights
from .mix_forcing import use_ground_truth_poses
from .objective import StepResult, compute_step
from .optim import build_optimizer, set_learning_rate, split_parameters
from .run_files import MetricsLog, plot_losses, save_image_grid
from .schedule import gt_pose_probability, lr_factor
from .state import STATE_FILE, load_training_state, restore_rng, save_training_state


@dataclass
class TrainSettings:
    """Every option of `yonosplat train` (defaults follow the paper's recipe)."""

    out: str
    data: list[str] = field(default_factory=list)
    steps: int = 1000
    stop_at: int | None = None  # end this invocation at this step (the schedule still spans `steps`)
    preset: str | None = None
    init: str | None = None
    resume: bool = False
    batch_size: int = 1
    lr: float = 2e-4
    backbone_lr_mult: float = 0.1
    weight_decay: float = 0.05
    warmup: int = 1000
    clip: float = 0.5
    min_views: int = 2
    max_views: int = 32
    targets: int = 4
    min_gap: int | None = None  # frames spanned by the context views (None = the dataset's default)
    max_gap: int | None = None
    flip: float = 0.5  # probability of a horizontal flip per scene
    image_size: tuple[int, int] | None = None  # (H, W); None = the preset's
    # Mix-forcing; None = the paper's proportions (80k and 100k of 150k steps).
    t_start: int | None = None
    t_end: int | None = None
    gt_final: float = 0.9
    intrinsics_dropout: float = 0.0  # share of steps where K is withheld (predicted focal conditions ICE)
    dtype: str = "auto"  # bf16 where the hardware has native bf16 (yonosplat.precision), else fp32
    checkpointing: bool = False
    val_every: int = 0  # 0 = only at the end
    save_every: int = 500
    log_every: int = 10
    device: str = "auto"
    seed: int = 0
    workers: int = 0
    threads: int | None = None  # torch CPU threads of this process (None = torch's choice)
    lpips: bool = True  # use LPIPS when its weights are present
    pose_weight: float = LossWeights.pose
    depth_weight: float = 0.0  # point-map loss on data with depth maps (not in the paper)
    geometry_only: bool = False  # no rendering: pose, intrinsics and point-map losses only

    def resolved_mix_forcing(self) -> tuple[int, int]:
        t_start = self.t_start if self.t_start is not None else round(self.steps * 80 / 150)
        t_end = self.t_end if self.t_end is not None else max(t_start, round(self.steps * 100 / 150))
        return t_start, t_end


@dataclass
class TrainResult:
    run_dir: Path
    start_step: int
    final_step: int
    last_row: dict
    seconds: float


# A factory of this rank's batches: (settings, model image size (H, W), rank, world size,
# first step) -> iterator of batch dicts. The default reads --data through yonosplat.data.
BatchFactory = Callable[[TrainSettings, tuple[int, int], int, int, int], Iterator[dict]]


def training_dtype(name: str, device: torch.device | None = None) -> torch.dtype | None:
    """The autocast dtype of training with --dtype ``name`` (None: plain fp32); "auto" picks for ``device``.
    int8 is an InputError: quantised layers have no gradients."""
    dtype = parse_dtype(name, device if device is not None else "cpu")
    if dtype == torch.int8:
        raise InputError("--dtype int8 is for inference only (its quantised layers cannot be trained); "
                         "train in auto, bf16 or fp32 and reconstruct with --dtype int8")
    return None if dtype == torch.float32 else dtype


def validate_settings(s: TrainSettings) -> None:
    """Reject impossible option combinations before anything is loaded."""
    problems = [f"--{f.name.replace('_', '-')} must be a finite number (got {getattr(s, f.name)})"
                for f in dataclasses.fields(s)
                if isinstance(getattr(s, f.name), float) and not math.isfinite(getattr(s, f.name))]
    if s.steps < 1:
        problems.append(f"--steps must be at least 1 (got {s.steps})")
    if s.stop_at is not None and not 1 <= s.stop_at <= s.steps:
        problems.append(f"--stop-at must lie in [1, --steps] (got {s.stop_at} with --steps {s.steps})")
    if s.batch_size < 1:
        problems.append(f"--batch-size must be at least 1 (got {s.batch_size})")
    if not 2 <= s.min_views <= s.max_views:
        problems.append(f"need 2 <= --min-views <= --max-views (got {s.min_views}, {s.max_views})")
    if not 0 <= s.flip <= 1:
        problems.append(f"--flip must lie in [0, 1] (got {s.flip})")
    if s.targets < 1:
        problems.append(f"--targets must be at least 1 (got {s.targets})")
    if s.lr <= 0 or s.backbone_lr_mult < 0 or s.weight_decay < 0 or s.clip < 0:
        problems.append("--lr must be positive; --backbone-lr-mult, --weight-decay and --clip non-negative")
    if s.pose_weight < 0 or s.depth_weight < 0:
        problems.append(f"--pose-weight and --depth-weight must not be negative (got {s.pose_weight}, {s.depth_weight})")
    if not 0 <= s.intrinsics_dropout <= 1:
        problems.append(f"--intrinsics-dropout must lie in [0, 1] (got {s.intrinsics_dropout})")
    if s.geometry_only and s.pose_weight == 0 and s.depth_weight == 0:
        problems.append("--geometry-only trains the pose and point-map losses; give --pose-weight or --depth-weight above 0")
    if s.threads is not None and s.threads < 1:
        problems.append(f"--threads must be at least 1 (got {s.threads})")
    if min(s.log_every, s.save_every, s.val_every) < 0:
        problems.append("--log-every, --save-every and --val-every must not be negative")
    if not s.resume and s.preset is None and s.init is None:
        problems.append("give --preset (a fresh network), --init CKPT (start from weights) or --resume")
    if s.preset is not None and s.preset not in PRESETS:
        problems.append(f"--preset {s.preset!r}: choose one of {', '.join(sorted(PRESETS))}")
    t_start, t_end = s.resolved_mix_forcing()
    if t_end < t_start:
        problems.append(f"--t-end ({t_end}) must not come before --t-start ({t_start})")
    if not 0 <= s.gt_final <= 1:
        problems.append(f"--gt-final must lie in [0, 1] (got {s.gt_final})")
    training_dtype(s.dtype)
    if problems:
        raise InputError("; ".join(problems))


# -- model set-up ------------------------------------------------------------------------

def _build_model(s: TrainSettings, run_dir: Path, log: Callable[[str], None]):
    """The network to train: resumed from RUN/, initialised from --init, or a fresh preset.
    Returns (model, step recorded in the checkpoint or None)."""
    from ..checkpoint import load_checkpoint
    from ..model.config import get_preset
    from ..model.network import YoNoSplat

    if s.resume:
        if not (run_dir / "model.safetensors").is_file():
            raise CheckpointError(f"--resume: {run_dir / 'model.safetensors'} does not exist; "
                                  "the run has not saved a checkpoint yet (start without --resume)")
        model, meta = load_checkpoint(run_dir)  # strict: a resumed run must match exactly
        return model, meta.get("step")
    if s.init:
        return _load_init(s, log), None
    return YoNoSplat(get_preset(s.preset)), None


def _load_init(s: TrainSettings, log: Callable[[str], None]):
    """Weights from an official .ckpt or from our format, loaded non-strictly (the only
    place where that is allowed): missing, unexpected and mis-shaped tensors are reported.
    The network is the --preset when given, else the checkpoint's own config (official
    layout for .ckpt files)."""
    from .. import checkpoint
    from ..model.config import get_preset
    from ..model.network import YoNoSplat

    path = Path(s.init)
    if not path.exists():
        raise FileNotFoundError(f"--init {path}: no such checkpoint; pass an official .ckpt, our "
                                "NAME.safetensors (with NAME.json) or a run folder")
    if path.suffix in {".ckpt", ".pt", ".pth"}:
        # The lead's restricted unpickler: tensors and plain containers only, no code runs.
        state = checkpoint.official_state_dict(checkpoint._load_pickle(path, False), path)
        config = get_preset(s.preset or "official")
    else:
        config, _meta = checkpoint.read_config(path)
        tensors_path, _ = checkpoint._pair_paths(path)
        state = checkpoint._load_safetensors(tensors_path)
        config = get_preset(s.preset) if s.preset else config
    model = YoNoSplat(config)
    expected = model.state_dict()
    misshaped = [k for k, v in state.items() if k in expected and v.shape != expected[k].shape]
    report = model.load_state_dict({k: v for k, v in state.items() if k not in misshaped}, strict=False)
    loaded = [k for k in state if k in expected and k not in misshaped]
    share = sum(expected[k].numel() for k in loaded) / max(1, sum(v.numel() for v in expected.values()))
    log(f"--init {path}: loaded {len(loaded)} of {len(expected)} tensors ({share:.0%} of the numbers); "
        f"{len(report.missing_keys)} missing, {len(report.unexpected_keys)} unexpected, {len(misshaped)} of another shape"
        + (f" (missing e.g. {report.missing_keys[:3]})" if report.missing_keys else "")
        + (f" (mis-shaped e.g. {misshaped[:3]})" if misshaped else ""))
    if share < 0.5:  # mostly random weights would pass for an initialised network
        raise CheckpointError(f"--init {path}: no tensor fits for most of the '{config.name}' network "
                              f"(only {share:.0%} of its weights); choose the --preset the checkpoint was trained as")
    return model


def _save_model(model, run_dir: Path, step: int, s: TrainSettings) -> None:
    """RUN/model.safetensors + RUN/config.json: `yonosplat.load_model(RUN)` reads it."""
    from ..checkpoint import save_checkpoint

    meta = {"name": f"{model.cfg.name} trained by yonosplat train ({Path(s.out).name}, step {step})",
            "trained": True, "step": step, "data": [str(d) for d in s.data], "dtype": s.dtype}
    save_checkpoint(model, run_dir, meta)


def _lpips_for(s: TrainSettings, device: torch.device, log: Callable[[str], None]):
    """The LPIPS loss module, or None with the reason recorded (never random weights)."""
    if not s.lpips:
        return None, "disabled by --no-lpips"
    from ..evaluation.lpips import load_lpips

    status = load_lpips(device)
    if status.model is None:
        log(f"LPIPS loss skipped: {status.reason}")
        return None, status.reason
    return status.model, None


# -- the loop ----------------------------------------------------------------------------

def train(s: TrainSettings, batches: BatchFactory | None = None, progress: bool = True,
          cancel=None, log: Callable[[str], None] | None = None) -> TrainResult:
    """Run (or continue) a training run; returns where it stopped.

    ``cancel`` is an object with ``is_set()`` (threading.Event): when it is set, the run saves
    its state at the last completed step and raises Cancelled. Ctrl-C does the same.
    """
    s = _with_saved_data(s)
    validate_settings(s)
    if s.threads:
        torch.set_num_threads(s.threads)
    ctx = ddp.context_from_env()
    device = ddp.device_for_process(s.device, ctx)
    ddp.init_process_group(ctx, device)
    log = log or (lambda message: print(message, flush=True))
    main_log = log if ctx.is_main else (lambda message: None)
    try:
        result = _run_training(s, ctx, device, batches, progress and ctx.is_main, cancel, main_log)
    except BaseException:
        ddp.destroy_process_group()  # no barrier: another rank may be gone
        raise
    # Every rank reaches the end before any tears the group down, so none exits while a
    # peer's last collective is still in flight.
    ddp.barrier(ctx)
    ddp.destroy_process_group()
    return result


def _with_saved_data(s: TrainSettings) -> TrainSettings:
    """--resume without --data reads the same folders the run was started with."""
    saved = Path(s.out) / "settings.json"
    if s.resume and not s.data and saved.is_file():
        return replace(s, data=list(json.loads(saved.read_text()).get("data", [])))
    return s


def _run_training(s, ctx, device, batches, show_progress, cancel, log) -> TrainResult:
    return _loop(_set_up(s, ctx, device, batches, log), show_progress, cancel, log)


# -- setting a run up --------------------------------------------------------------------

@dataclass
class _Run:
    """What the step loop works on, built once by _set_up."""

    s: TrainSettings
    ctx: ddp.DistributedContext
    device: torch.device
    run_dir: Path
    model: torch.nn.Module
    net: torch.nn.Module  # the model, or its DistributedDataParallel wrapper
    optimizer: torch.optim.Optimizer
    generator: torch.Generator  # the loop's own draws (mix-forcing, intrinsics dropout)
    start_step: int
    end_step: int
    stream: Iterator[dict]
    val_batch: dict | None
    weights: LossWeights
    dtype: torch.dtype | None
    params: list
    lpips_model: torch.nn.Module | None
    settings_record: dict
    metrics: MetricsLog


def _set_up(s, ctx, device, batches, log) -> _Run:
    run_dir = _prepare_run_dir(s, ctx)
    if batches is None:  # bad --data fails before anything is built
        _check_data(s.data)
    model, checkpoint_step = _model_to_train(s, run_dir, device, log)
    optimizer = build_optimizer(model, s.lr, s.backbone_lr_mult, s.weight_decay)
    # The loop's own draws (mix-forcing, intrinsics dropout) come from this generator, the same
    # on all ranks; the data's draws are seeded by (seed, epoch, scene) in yonosplat.data; ranks
    # differ only in the batches they read.
    generator = torch.Generator().manual_seed(s.seed)
    end_step = s.stop_at if s.stop_at is not None else s.steps
    start_step = _resume_state(s, run_dir, optimizer, generator, checkpoint_step, end_step, log)

    lpips_model, lpips_skip_reason = _lpips_for(s, device, log)
    image_size = tuple(s.image_size or model.cfg.image_size)
    settings_record = _settings_record(s, ctx, image_size, lpips_model, lpips_skip_reason)
    metrics = MetricsLog.resume(run_dir / "metrics.jsonl", start_step) if s.resume else MetricsLog(run_dir / "metrics.jsonl")
    if ctx.is_main:
        with atomic_write(run_dir / "settings.json", "w") as handle:
            json.dump(settings_record, handle, indent=2)

    net = model
    if ctx.enabled:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)
    stream = (batches or default_batches)(s, image_size, ctx.rank, ctx.world_size, start_step)
    val_batch = None
    if ctx.is_main and batches is None:
        from .batches import validation_batch

        val_batch = _to_device(validation_batch(s, image_size), device)
    weights = LossWeights(lpips=LossWeights.lpips if lpips_model is not None else 0.0,
                          pose=s.pose_weight, depth=s.depth_weight)
    params = [p for group in split_parameters(model) for p in group]
    return _Run(s, ctx, device, run_dir, model, net, optimizer, generator, start_step, end_step, stream, val_batch,
                weights, training_dtype(s.dtype, device), params, lpips_model, settings_record, metrics)


def _prepare_run_dir(s: TrainSettings, ctx) -> Path:
    """RUN/, made by rank 0 once the options allow it (every rank waits for it)."""
    run_dir = Path(s.out)
    if s.resume and not run_dir.is_dir():
        raise FileNotFoundError(f"--resume: run folder {run_dir} does not exist; start without --resume")
    if not s.resume and (run_dir / STATE_FILE).is_file():
        raise InputError(f"--out {run_dir} already holds a training run; pass --resume to continue it "
                         "or choose another --out")
    if ctx.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
    ddp.barrier(ctx)
    return run_dir


def _check_data(folders: list[str]) -> None:
    from ..data.dataset import detect_layout

    for folder in folders:
        detect_layout(folder, "train")


def _model_to_train(s: TrainSettings, run_dir: Path, device: torch.device, log: Callable[[str], None]):
    """The network on ``device`` in training mode, at --image-size, with --checkpointing and
    --geometry-only applied. Returns (model, the step its checkpoint records or None)."""
    torch.manual_seed(s.seed)  # the same initial weights on every rank (DDP also broadcasts them)
    model, checkpoint_step = _build_model(s, run_dir, log)
    if s.image_size:  # the saved config records the resolution the network was trained at
        patch = model.cfg.patch_size
        if any(side % patch for side in s.image_size):
            raise InputError(f"--image-size {s.image_size[0]}x{s.image_size[1]}: both sides must be multiples of the "
                             f"network's {patch}-pixel patch, e.g. {patch * 16}x{patch * 20}")
        model.cfg = dataclasses.replace(model.cfg, image_size=tuple(s.image_size))
    model = model.to(device)
    model.train()
    if s.checkpointing:
        if device.type != "cuda":
            log("note: --checkpointing on the CPU only saves memory; it makes steps slower")
        model.set_gradient_checkpointing(True)
    if s.geometry_only:  # heads that no geometric loss reaches stay as they are (DDP needs them frozen)
        for parameter in model.parameters_unused_by_geometry(with_depth=s.depth_weight > 0):
            parameter.requires_grad_(False)
    return model, checkpoint_step


def _resume_state(s: TrainSettings, run_dir: Path, optimizer, generator, checkpoint_step, end_step: int,
                  log: Callable[[str], None]) -> int:
    """With --resume, the optimizer and generator state of RUN/training_state.pt; returns the
    step to start from (0 for a new run)."""
    if not s.resume:
        return 0
    state = load_training_state(run_dir)
    start_step = int(state["step"])
    if checkpoint_step is not None and int(checkpoint_step) != start_step:
        raise CheckpointError(
            f"--resume: {run_dir} holds a model of step {checkpoint_step} but a training state of step "
            f"{start_step} (a save was interrupted); delete the newer files or start a new run")
    optimizer.load_state_dict(state["optimizer"])
    restore_rng(state["rng"], generator)
    if start_step >= end_step:
        log(f"--resume: the run already reached step {start_step} (this invocation ends at {end_step}); "
            "nothing to do")
    return start_step


def _settings_record(s: TrainSettings, ctx, image_size, lpips_model, lpips_skip_reason) -> dict:
    """RUN/settings.json: the options as run, with what was decided from them."""
    return {**asdict(s), "image_size": list(image_size), "world_size": ctx.world_size,
            "lpips_used": lpips_model is not None, "lpips_skip_reason": lpips_skip_reason,
            "mix_forcing": dict(zip(("t_start", "t_end"), s.resolved_mix_forcing()))}


# -- the loop ----------------------------------------------------------------------------

@dataclass
class _Tally:
    """What the loop counts: the values since the last log row, and this invocation's
    steps, examples and scenes (for ddp.json)."""

    run_start: float
    window_start: float
    window: dict[str, list[float]] = field(default_factory=dict)
    steps: int = 0
    examples: int = 0
    keys: list[str] = field(default_factory=list)  # the scenes this rank trained on (first 100)
    skipped: int = 0
    last_row: dict = field(default_factory=dict)
    warned_no_depth: bool = False


@dataclass
class _StepOutcome:
    batch: dict
    result: StepResult
    p_gt: float
    use_gt: bool
    grad_norm: float


def _loop(run: _Run, show_progress: bool, cancel, log: Callable[[str], None]) -> TrainResult:
    bar = None
    if show_progress:
        from tqdm import tqdm

        bar = tqdm(total=run.end_step, initial=run.start_step, desc="train", unit="step", dynamic_ncols=True)
    now = time.perf_counter()
    tally = _Tally(run_start=now, window_start=now)
    step = run.start_step
    try:
        while step < run.end_step:
            if cancel is not None and cancel.is_set():
                raise Cancelled(f"training cancelled at step {step}")
            done = _optimise(run, tally, step, log)
            step += 1
            _tally_step(tally, done, bar)
            is_last = step == run.end_step
            if (run.s.log_every and step % run.s.log_every == 0) or is_last:
                _log_row(run, tally, step, done.p_gt)
            if run.ctx.is_main and ((run.s.val_every and step % run.s.val_every == 0) or is_last):
                run.metrics.append(_validation_row(run.model, run.val_batch, step, run.run_dir, run.dtype))
            if (run.s.save_every and step % run.s.save_every == 0) or is_last:
                _save_all(run, step)
    except (KeyboardInterrupt, Cancelled):
        if step > run.start_step:  # keep what was learned so --resume continues from here
            _save_all(run, step)
            log(f"stopped at step {step}; state saved in {run.run_dir} (continue with --resume)")
        raise
    finally:
        if bar is not None:
            bar.close()

    _write_ddp_record(run, tally, step)
    return TrainResult(run.run_dir, run.start_step, step, tally.last_row, time.perf_counter() - tally.run_start)


def _optimise(run: _Run, tally: _Tally, step: int, log: Callable[[str], None]) -> _StepOutcome:
    """One optimiser step on this rank's next batch (skipped on every rank when any rank's
    loss is not finite, so the weights stay identical)."""
    s = run.s
    batch = _to_device(next(run.stream), run.device)
    if s.depth_weight > 0 and "depth" not in batch["context"] and not tally.warned_no_depth:
        tally.warned_no_depth = True
        log(f"--depth-weight {s.depth_weight}: step {step + 1} has no depth maps (only synthetic data "
            "carries them); the point-map loss is left out wherever depth is missing")
    if run.val_batch is None and run.ctx.is_main:
        run.val_batch = batch  # batches from elsewhere: watch the first one improve
    t_start, t_end = s.resolved_mix_forcing()
    p_gt = gt_pose_probability(step, t_start, t_end, s.gt_final)
    use_gt = use_ground_truth_poses(p_gt, run.generator)
    give_k = not use_ground_truth_poses(s.intrinsics_dropout, run.generator)
    set_learning_rate(run.optimizer, lr_factor(step, s.steps, s.warmup))

    result = compute_step(run.net, batch, use_gt, run.weights, run.lpips_model, run.dtype, give_k,
                          render=not s.geometry_only)
    finite = torch.tensor([1.0 if math.isfinite(float(result.loss.detach())) else 0.0], device=run.device)
    if run.ctx.enabled:
        torch.distributed.all_reduce(finite, op=torch.distributed.ReduceOp.MIN)
    run.optimizer.zero_grad(set_to_none=True)
    if finite.item() > 0:
        result.loss.backward()
        grad_norm = float(torch.nn.utils.clip_grad_norm_(run.params, s.clip if s.clip > 0 else float("inf")))
        run.optimizer.step()
    else:
        tally.skipped += 1
        grad_norm = float("nan")
        log(f"step {step + 1}: non-finite loss, step skipped")
    return _StepOutcome(batch, result, p_gt, use_gt, grad_norm)


def _tally_step(tally: _Tally, done: _StepOutcome, bar) -> None:
    """Add a finished step to the tally and the progress bar."""
    tally.steps += 1
    tally.examples += int(done.batch["context"]["image"].shape[0])
    tally.keys.extend(list(done.batch.get("key") or [])[: max(0, 100 - len(tally.keys))])
    result = done.result
    for key, value in {"loss": float(result.loss.detach()), **result.parts, "grad_norm": done.grad_norm,
                       "used_gt_poses": float(done.use_gt)}.items():
        tally.window.setdefault(key, []).append(value)
    if bar is not None:
        bar.update(1)
        bar.set_postfix(loss=f"{float(result.loss.detach()):.4f}", psnr=f"{result.parts['psnr']:.1f}",
                        rot=f"{math.degrees(result.parts['pose_rot_rad']):.1f}deg")


def _log_row(run: _Run, tally: _Tally, step: int, p_gt: float) -> None:
    """A metrics row of the window's means over all ranks (a collective: every rank calls it)."""
    means = {k: _nanmean(v) for k, v in tally.window.items()}
    means = ddp.average_scalars(means, run.ctx, run.device)
    now = time.perf_counter()
    row = {"step": step, **means, "lr": run.optimizer.param_groups[0]["lr"], "p_gt": p_gt,
           "seconds": now - tally.window_start, "steps_in_row": len(tally.window["loss"]),
           "elapsed": now - tally.run_start, "skipped": tally.skipped, "lpips_used": run.lpips_model is not None}
    tally.window, tally.window_start = {}, now
    tally.last_row = row
    if run.ctx.is_main:
        run.metrics.append(row)


def _nanmean(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return sum(finite) / len(finite) if finite else float("nan")


def _to_device(batch: dict, device: torch.device) -> dict:
    def move(x):
        if isinstance(x, torch.Tensor):
            return x.to(device, non_blocking=True)
        if isinstance(x, dict):
            return {k: move(v) for k, v in x.items()}
        return x

    return move(batch)


@torch.no_grad()
def _validation_row(model, batch, step, run_dir, dtype) -> dict:
    """Render the fixed batch with ground-truth poses and with predicted poses (rank 0
    only, on the bare module: no collective runs); save the grid
    (context | target GT | render with GT poses) of its first scene."""
    model.eval()
    try:
        posed = compute_step(model, batch, True, LossWeights(), None, dtype)
        pose_free = compute_step(model, batch, False, LossWeights(), None, dtype)
    finally:
        model.train()
    row = {"step": step, "val_psnr": posed.parts["psnr"], "val_psnr_pred_poses": pose_free.parts["psnr"],
           "val_pose_rot_rad": pose_free.parts["pose_rot_rad"]}
    save_image_grid(batch["context"]["image"][0], batch["target"]["image"][0], posed.renders[0],
                    run_dir / "val" / f"step_{step:06d}.png")
    return row


def _save_all(run: _Run, step: int) -> None:
    """Model first, then the state naming its step: a crash in between leaves a model that is
    newer than the state, which --resume detects through the step in the model's metadata."""
    if run.ctx.is_main:
        _save_model(run.model, run.run_dir, step, run.s)
        save_training_state(run.run_dir, step, run.optimizer, run.generator, run.settings_record)
        plot_losses([r for r in run.metrics.rows if "loss" in r], run.run_dir / "loss.png")
    ddp.barrier(run.ctx)


def _write_ddp_record(run: _Run, tally: _Tally, final_step: int) -> None:
    """RUN/ddp.json: what each rank did (gathered to rank 0) and a checksum of each rank's
    weights -- equal checksums show that the ranks' gradients were averaged."""
    ctx = run.ctx
    mine = {"rank": ctx.rank, "steps": tally.steps, "examples": tally.examples, "scene_keys": tally.keys,
            "weight_checksum": float(sum(p.detach().double().sum() for p in run.model.parameters()))}
    if ctx.enabled:
        gathered: list = [None] * ctx.world_size
        torch.distributed.all_gather_object(gathered, mine)
    else:
        gathered = [mine]
    if ctx.is_main:
        record = {"world_size": ctx.world_size, "start_step": run.start_step, "final_step": final_step,
                  "backend": torch.distributed.get_backend() if ctx.enabled else None, "ranks": gathered}
        with atomic_write(run.run_dir / "ddp.json", "w") as handle:
            json.dump(record, handle, indent=2)


def default_batches(s: TrainSettings, image_size, rank: int, world_size: int, start_step: int) -> Iterator[dict]:
    from .batches import batches_from_folders

    return batches_from_folders(s, image_size, rank, world_size, start_step)
