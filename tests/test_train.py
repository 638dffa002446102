"""Training: schedules, losses and frame alignment on tensors; then short real CPU runs of
`yonosplat train` (tiny preset, tiny images) on RE10K-style chunks written on the fly:
the loss falls, the checkpoint loads with yonosplat.load_model, --resume continues, and
torchrun with two processes trains with both."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from yonosplat.core.geometry import invert_rigid, quat_to_matrix
from yonosplat.core.geometry import rotation_angle
from yonosplat.train.losses import pose_loss, relative_poses
from yonosplat.train.mix_forcing import targets_in_predicted_frame
from yonosplat.train.schedule import gt_pose_probability, lr_factor

ROOT = Path(__file__).resolve().parents[1]
PYTHON = sys.executable


def random_poses(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    c2w = torch.eye(4).repeat(n, 1, 1)
    c2w[:, :3, :3] = quat_to_matrix(torch.randn(n, 4, generator=g))
    c2w[:, :3, 3] = torch.randn(n, 3, generator=g)
    return c2w


# -- schedules ----------------------------------------------------------------------------

def test_lr_warms_up_linearly_then_decays_by_cosine():
    assert lr_factor(0, 100, 10) == pytest.approx(0.1)
    assert lr_factor(9, 100, 10) == pytest.approx(1.0)
    assert lr_factor(55, 100, 10) == pytest.approx(0.5)  # half way through the decay
    assert lr_factor(100, 100, 10) == pytest.approx(0.0, abs=1e-12)
    factors = [lr_factor(s, 100, 10) for s in range(10, 101)]
    assert all(a >= b for a, b in zip(factors, factors[1:]))


def test_mix_forcing_probability_follows_t_start_t_end_and_final_ratio():
    assert gt_pose_probability(0, 80, 100, 0.9) == 1.0
    assert gt_pose_probability(80, 80, 100, 0.9) == 1.0
    assert gt_pose_probability(90, 80, 100, 0.9) == pytest.approx(0.95)
    assert gt_pose_probability(100, 80, 100, 0.9) == pytest.approx(0.9)
    assert gt_pose_probability(10_000, 80, 100, 0.9) == pytest.approx(0.9)
    with pytest.raises(ValueError, match="gt-final"):
        gt_pose_probability(0, 80, 100, 1.5)


# -- losses -------------------------------------------------------------------------------

def test_pose_loss_is_zero_for_the_truth_and_ignores_the_world_frame():
    gt = random_poses(4, seed=1)[None]
    world_change = random_poses(1, seed=2)[0]
    moved = world_change @ gt  # same relative poses, another world frame
    total, rotation, translation = pose_loss(moved, gt)
    # the rotation term bottoms out at arccos(1 - 1e-6) = 1.4e-3 rad (the gradient-safe clamp)
    assert float(rotation) < 2e-3 and float(translation) < 1e-8 and float(total) < 2e-3
    wrong = gt.clone()
    wrong[0, 2, :3, 3] += 0.5
    total_wrong, _, translation_wrong = pose_loss(wrong, gt)
    assert float(translation_wrong) > 1e-3 and float(total_wrong) > 0.1


def test_pose_loss_uses_all_ordered_pairs_and_geodesic_angles():
    gt = random_poses(3, seed=3)[None]
    assert relative_poses(gt).shape == (1, 6, 4, 4)
    rel = relative_poses(gt)
    expected = invert_rigid(gt[0, 2]) @ gt[0, 0]  # the pair (i=2, j=0) is the 5th off-diagonal entry
    assert torch.allclose(rel[0, 4], expected, atol=1e-5)
    angle = torch.tensor(0.7)
    rot = torch.eye(3)
    rot[0, 0], rot[0, 1], rot[1, 0], rot[1, 1] = angle.cos(), -angle.sin(), angle.sin(), angle.cos()
    assert float(rotation_angle(torch.eye(3), rot, eps=1e-6)) == pytest.approx(0.7, abs=1e-4)


def test_targets_follow_the_predicted_frame_under_a_similarity():
    """If the predicted context poses equal the ground truth under a rotation, translation and
    scale, the aligned targets must be the ground-truth targets under that same similarity."""
    gt_ctx = random_poses(3, seed=4)[None]
    gt_tgt = random_poses(2, seed=5)[None]
    world = random_poses(1, seed=6)[0]
    scale = 2.5

    def similarity(c2w):
        out = c2w.clone()
        out[..., :3, 3] = out[..., :3, 3] * scale
        return world @ out

    pred_ctx = similarity(gt_ctx)
    aligned, s = targets_in_predicted_frame(gt_ctx, gt_tgt, pred_ctx)
    assert float(s) == pytest.approx(scale, rel=1e-4)
    assert torch.allclose(aligned, similarity(gt_tgt), atol=1e-4)


def test_adamw_gives_the_pretrained_encoder_and_decoder_the_lower_rate():
    from yonosplat.model.config import get_preset
    from yonosplat.model.network import YoNoSplat
    from yonosplat.train.optim import build_optimizer, set_learning_rate

    model = YoNoSplat(get_preset("tiny"))
    optimizer = build_optimizer(model, lr=2e-4, backbone_lr_mult=0.1, weight_decay=0.05)
    by_name = {g["name"]: g for g in optimizer.param_groups}
    names = {id(p): n for n, p in model.named_parameters()}
    pretrained = {names[id(p)] for p in by_name["pretrained"]["params"]}
    heads = {names[id(p)] for p in by_name["heads"]["params"]}
    assert pretrained and all(n.startswith(("backbone.encoder.", "backbone.decoder.")) for n in pretrained)
    assert any(n.startswith("point_head.") for n in heads) and any(n.startswith("camera_head.") for n in heads)
    assert pretrained | heads == set(names.values()) and not pretrained & heads
    assert by_name["heads"]["lr"] == pytest.approx(2e-4) and by_name["pretrained"]["lr"] == pytest.approx(2e-5)
    assert by_name["heads"]["betas"] == (0.9, 0.95) and by_name["heads"]["weight_decay"] == 0.05
    set_learning_rate(optimizer, 0.5)
    assert by_name["pretrained"]["lr"] == pytest.approx(1e-5)


# -- a tiny RE10K-style dataset, rendered from random Gaussians ----------------------------

def look_at(centre: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """OpenCV camera-to-world at ``centre`` looking at ``target`` (y down)."""
    forward = (target - centre) / (target - centre).norm()
    right = torch.linalg.cross(torch.tensor([0.0, 1.0, 0.0]), forward)
    right = right / right.norm()
    down = torch.linalg.cross(forward, right)
    c2w = torch.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, down, forward, centre
    return c2w


def write_dataset(root: Path, scenes: int = 2, frames: int = 8, size: int = 56) -> Path:
    """RE10K-style chunks (one per scene) under root/train, from 400 random Gaussians per
    scene seen by cameras on an arc; returns root."""
    from yonosplat.data import re10k
    from yonosplat.core.geometry import invert_rigid as inverse
    from yonosplat.render import rasterize

    mapping = {}
    for index in range(scenes):
        g = torch.Generator().manual_seed(100 + index)
        n = 400
        means = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([2.0, 2.0, 1.0])
        scales = 0.05 + 0.1 * torch.rand(n, 3, generator=g)
        quats = torch.randn(n, 4, generator=g)
        colors = torch.rand(n, 3, generator=g)
        opacities = 0.6 + 0.4 * torch.rand(n, generator=g)
        angles = torch.linspace(-0.35, 0.35, frames)
        c2w = torch.stack([look_at(torch.stack([3 * a.sin(), torch.tensor(0.1), -3 * a.cos()]), torch.zeros(3))
                           for a in angles])
        K_norm = torch.tensor([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]]).expand(frames, 3, 3)
        K_pix = K_norm.clone()
        K_pix[:, :2] *= size
        with torch.no_grad():
            images, _, _ = rasterize(means, quats, scales, opacities, colors, inverse(c2w), K_pix, size, size,
                                     backgrounds=torch.full((frames, 3), 0.2))
        pixels = (images.clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy()
        example = re10k.make_example(f"scene{index}", list(pixels), c2w.double().numpy(), K_norm.double().numpy())
        name = f"{index:06d}.torch"
        re10k.write_chunk(root / "train" / name, [example])
        mapping[example["key"]] = name
    re10k.write_index(root / "train", mapping)
    return root


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory) -> Path:
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # see one_thread below
    try:
        return write_dataset(tmp_path_factory.mktemp("train_data"))
    finally:
        torch.set_num_threads(before)


# -- real training runs -------------------------------------------------------------------

@pytest.fixture()
def one_thread():
    """Two cores shared by many processes: one torch thread per run avoids OpenMP threads
    spinning against each other (10x faster here), and gives bit-repeatable steps."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def settings(data: Path, out: Path, steps: int, **overrides):
    from yonosplat.train.loop import TrainSettings

    options = dict(out=str(out), data=[str(data)], steps=steps, preset="tiny", image_size=(56, 56),
                   min_views=2, max_views=2, targets=2, lr=1e-3, warmup=3, log_every=1, save_every=0,
                   dtype="fp32", seed=0)
    options.update(overrides)
    return TrainSettings(**options)


def read_rows(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_loss_falls_and_the_checkpoint_loads_with_load_model(dataset_dir, tmp_path, one_thread):
    import yonosplat
    from safetensors.torch import load_file
    from yonosplat.train.loop import train

    run = tmp_path / "run"
    # Ground-truth poses throughout (t_start = steps), no flips: a fixed problem to overfit;
    # The default precision (bf16 autocast where the CPU has native bf16, else fp32; the
    # other runs use fp32 for bit-exact comparisons).
    result = train(settings(dataset_dir, run, 30, t_start=30, flip=0.0, val_every=15, dtype="auto"), progress=False)
    assert result.final_step == 30
    rows = [r for r in read_rows(run) if "loss" in r]
    assert [r["step"] for r in rows] == list(range(1, 31))
    assert {"loss_mse", "loss_opacity", "loss_intrinsics", "loss_pose", "lr", "p_gt", "seconds"} <= set(rows[0])
    first = sum(r["loss"] for r in rows[:5]) / 5
    last = sum(r["loss"] for r in rows[-5:]) / 5
    assert last < 0.7 * first, (first, last)
    assert sum(r["loss_mse"] for r in rows[-5:]) < sum(r["loss_mse"] for r in rows[:5])
    assert (run / "val" / "step_000015.png").is_file() and (run / "val" / "step_000030.png").is_file()
    assert (run / "loss.png").stat().st_size > 1000
    # LPIPS takes part exactly when its real VGG weights are on this machine; else the reason is recorded.
    from yonosplat.evaluation.lpips import load_lpips

    available = load_lpips().model is not None
    recorded = json.loads((run / "settings.json").read_text())
    assert recorded["lpips_used"] is available and all(r["lpips_used"] is available for r in rows)
    assert ("loss_lpips" in rows[0]) is available
    assert bool(recorded["lpips_skip_reason"]) is not available

    model = yonosplat.load_model(str(run), device="cpu")  # the run folder is a checkpoint
    saved = load_file(str(run / "model.safetensors"))
    state = model.state_dict()
    assert set(saved) == set(state)
    assert all(torch.equal(state[k].cpu(), saved[k]) for k in saved)
    assert model.cfg.name == "tiny" and model.info["trained"] is True and model.info["step"] == 30
    assert model.cfg.image_size == (56, 56)  # reconstruct feeds it images at the size it learned
    named = yonosplat.load_model(str(run / "model.safetensors"), device="cpu")  # so is its weights file
    assert named.cfg == model.cfg and all(torch.equal(named.state_dict()[k], state[k]) for k in state)


class CancelAfter:
    """A cancel flag (like threading.Event) that becomes set after ``checks`` look-ups; the
    loop looks once before each step."""

    def __init__(self, checks: int):
        self.left = checks

    def is_set(self) -> bool:
        self.left -= 1
        return self.left < 0


def test_a_cancelled_run_resumes_exactly_where_an_uninterrupted_run_would_be(dataset_dir, tmp_path, one_thread):
    from safetensors.torch import load_file
    from yonosplat.errors import Cancelled
    from yonosplat.train.loop import train

    # Mix-forcing: ground-truth poses at step 1, predicted poses from step 2 on, so the
    # predicted-frame branch runs and the resumed generator state matters.
    common = dict(t_start=0, t_end=1, gt_final=0.0, max_views=3)
    straight = tmp_path / "straight"
    train(settings(dataset_dir, straight, 4, **common), progress=False)
    split = tmp_path / "split"
    with pytest.raises(Cancelled):
        train(settings(dataset_dir, split, 4, **common), progress=False, cancel=CancelAfter(2))
    assert torch.load(split / "training_state.pt", weights_only=True)["step"] == 2
    resumed = train(settings(dataset_dir, split, 4, resume=True, **common), progress=False)
    assert (resumed.start_step, resumed.final_step) == (2, 4)

    rows_a = [r for r in read_rows(straight) if "loss" in r]
    rows_b = [r for r in read_rows(split) if "loss" in r]
    assert [r["step"] for r in rows_b] == [1, 2, 3, 4]
    assert [r["used_gt_poses"] for r in rows_b] == [1.0, 0.0, 0.0, 0.0]
    assert [r["loss"] for r in rows_a] == pytest.approx([r["loss"] for r in rows_b], rel=1e-6)
    a, b = load_file(str(straight / "model.safetensors")), load_file(str(split / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)

    # --stop-at ends an invocation early on the same schedule; --resume finishes it identically.
    staged = tmp_path / "staged"
    first = train(settings(dataset_dir, staged, 4, stop_at=2, **common), progress=False)
    assert first.final_step == 2 and torch.load(staged / "training_state.pt", weights_only=True)["step"] == 2
    train(settings(dataset_dir, staged, 4, resume=True, **common), progress=False)
    c = load_file(str(staged / "model.safetensors"))
    assert all(torch.equal(a[k], c[k]) for k in a)
    with pytest.raises(ValueError, match="--stop-at"):
        train(settings(dataset_dir, tmp_path / "bad", 4, stop_at=5), progress=False)


def test_bad_inputs_get_errors_that_name_them(dataset_dir, tmp_path):
    from yonosplat.errors import CheckpointError, InputError
    from yonosplat.train.loop import train

    with pytest.raises(InputError, match="no dataset found"):
        train(settings(tmp_path, tmp_path / "r1", 1), progress=False)
    (tmp_path / "r2").mkdir()
    with pytest.raises(CheckpointError, match="--resume: .* does not exist"):
        train(settings(dataset_dir, tmp_path / "r2", 1, resume=True), progress=False)
    with pytest.raises(ValueError, match="--min-views"):
        train(settings(dataset_dir, tmp_path / "r3", 1, min_views=3, max_views=2), progress=False)
    (tmp_path / "r4").mkdir()
    (tmp_path / "r4" / "training_state.pt").write_bytes(b"")
    with pytest.raises(InputError, match="already holds a training run; pass --resume"):
        train(settings(dataset_dir, tmp_path / "r4", 1), progress=False)


# -- the command line and torchrun --------------------------------------------------------

def command_env() -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return env


def test_cli_help_lists_the_training_options():
    done = subprocess.run([PYTHON, "-m", "yonosplat.cli", "train", "--help"], capture_output=True, text=True,
                          env=command_env(), timeout=120)
    assert done.returncode == 0, done.stderr
    for option in ("--preset", "--data", "--steps", "--out", "--init", "--resume", "--backbone-lr-mult",
                   "--t-start", "--gt-final", "--dtype", "--checkpointing", "--val-every"):
        assert option in done.stdout


def test_cli_reports_a_missing_data_folder_in_one_line(tmp_path):
    missing = tmp_path / "no_such_data"
    done = subprocess.run([PYTHON, "-m", "yonosplat.cli", "train", "--preset", "tiny", "--data", str(missing),
                           "--steps", "1", "--out", str(tmp_path / "run")], capture_output=True, text=True,
                          env=command_env(), timeout=120)
    assert done.returncode == 2
    assert f"--data {missing}: not a folder" in done.stderr and "Traceback" not in done.stderr


def test_torchrun_two_processes_both_train(dataset_dir, tmp_path):
    run = tmp_path / "ddp"
    torchrun = Path(PYTHON).with_name("torchrun")
    command = [str(torchrun), "--standalone", "--nproc_per_node=2", "-m", "yonosplat.cli", "train",
               "--preset", "tiny", "--data", str(dataset_dir), "--steps", "3", "--out", str(run),
               "--image-size", "28", "--max-views", "2", "--targets", "2", "--log-every", "1", "--quiet",
               "--checkpointing", "--threads", "1"]  # gradient checkpointing under DDP; bf16 (the default)
    done = subprocess.run(command, capture_output=True, text=True, env=command_env(), timeout=300)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    record = json.loads((run / "ddp.json").read_text())
    assert record["world_size"] == 2 and record["backend"] == "gloo"
    ranks = sorted(record["ranks"], key=lambda r: r["rank"])
    assert [r["rank"] for r in ranks] == [0, 1]
    assert [r["steps"] for r in ranks] == [3, 3]
    # Sharding: at every step the two ranks read different global batches (two scenes, so
    # at step 1 rank 0 has one scene and rank 1 the other).
    assert ranks[0]["scene_keys"][0] != ranks[1]["scene_keys"][0]
    # Averaged gradients keep the replicas identical.
    assert ranks[0]["weight_checksum"] == pytest.approx(ranks[1]["weight_checksum"], rel=1e-9)
    assert [r["step"] for r in read_rows(run) if "loss" in r] == [1, 2, 3]


def test_torchrun_geometry_only_steps_leave_heads_without_gradients_and_still_sync(dataset_dir, tmp_path):
    """Under --geometry-only the Gaussian heads get no gradient on any rank; DDP must accept
    that (it fails by default when a parameter goes without a gradient)."""
    run = tmp_path / "ddp_geometry"
    torchrun = Path(PYTHON).with_name("torchrun")
    command = [str(torchrun), "--standalone", "--nproc_per_node=2", "-m", "yonosplat.cli", "train",
               "--preset", "tiny", "--data", str(dataset_dir), "--steps", "3", "--out", str(run),
               "--image-size", "28", "--max-views", "2", "--targets", "1", "--log-every", "1", "--quiet",
               "--threads", "1", "--geometry-only", "--pose-weight", "1"]
    done = subprocess.run(command, capture_output=True, text=True, env=command_env(), timeout=300)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    ranks = sorted(json.loads((run / "ddp.json").read_text())["ranks"], key=lambda r: r["rank"])
    assert [r["steps"] for r in ranks] == [3, 3]
    assert ranks[0]["weight_checksum"] == pytest.approx(ranks[1]["weight_checksum"], rel=1e-9)


def test_ranks_read_disjoint_batches_and_a_resume_picks_up_the_next_one():
    from yonosplat.data.dataset import ViewCountBatchSampler
    from yonosplat.train.batches import rank_batches

    def take(iterator, n):
        return [next(iterator) for _ in range(n)]

    sampler = ViewCountBatchSampler(5, 1, 2, 4, seed=3)  # 5 scenes, 5 batches per epoch
    rank0 = take(rank_batches(sampler, 0, 2, 0), 5)
    rank1 = take(rank_batches(sampler, 1, 2, 1), 5)
    # Together the two ranks read the global batches 0..9 = two whole epochs, each scene
    # once per epoch, and never the same batch at the same step.
    for epoch in (0, 1):
        seen = sorted(i for batch in rank0 + rank1 for (e, i, _) in batch if e == epoch)
        assert seen == [0, 1, 2, 3, 4]
    assert all(a != b for a, b in zip(rank0, rank1))
    # A run resumed at step 3 continues rank 0 with its 4th batch.
    assert take(rank_batches(sampler, 0, 2, 3 * 2 + 0), 2) == rank0[3:5]


def test_init_loads_our_checkpoints_and_lightning_style_ckpt_files_and_reports_mismatches(dataset_dir, tmp_path, one_thread):
    from yonosplat.checkpoint import save_checkpoint
    from yonosplat.errors import CheckpointError
    from yonosplat.model.config import get_preset
    from yonosplat.model.network import YoNoSplat
    from yonosplat.train.loop import train

    torch.manual_seed(5)
    source = YoNoSplat(get_preset("tiny"))
    ours = save_checkpoint(source, tmp_path / "start.safetensors", {"name": "start"})
    # The official release layout: a Lightning pickle whose model tensors sit under "encoder.".
    lightning = tmp_path / "start.ckpt"
    torch.save({"state_dict": {f"encoder.{k}": v for k, v in source.state_dict().items()}, "global_step": 7}, lightning)
    total = len(source.state_dict())

    for path in (ours, lightning):
        messages = []
        run = tmp_path / f"init_{path.suffix[1:]}"
        train(settings(dataset_dir, run, 1, init=str(path), preset="tiny", lr=1e-12, image_size=(28, 28)),
              progress=False, log=messages.append)
        assert any(f"loaded {total} of {total} tensors (100% of the numbers); 0 missing" in m for m in messages), messages
        # One step at a vanishing learning rate: the weights are (nearly) the initial ones.
        trained = YoNoSplat(get_preset("tiny"))
        from safetensors.torch import load_file

        trained.load_state_dict(load_file(str(run / "model.safetensors")))
        key = "backbone.encoder.patch_embed.proj.weight"
        assert torch.allclose(trained.state_dict()[key], source.state_dict()[key], atol=1e-6)

    with pytest.raises(CheckpointError, match="no tensor fits"):
        train(settings(dataset_dir, tmp_path / "wrong", 1, init=str(ours), preset="small"), progress=False,
              log=lambda m: None)


def test_training_saves_without_matplotlib(tmp_path, monkeypatch):
    """matplotlib is optional (the 'plot' extra; a GPU machine's Python may lack it): the loss
    plot is left out, and saving a run does not fail."""
    from yonosplat.train.run_files import plot_losses

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now raises ImportError
    plot_losses([{"step": 1, "loss": 0.5}, {"step": 2, "loss": 0.4}], tmp_path / "loss.png")
    assert not (tmp_path / "loss.png").exists()
