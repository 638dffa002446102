"""Resumable training state: RUN/training_state.pt beside the model checkpoint.

The model weights go into RUN/model.safetensors + RUN/config.json (the project's checkpoint
format in its folder form, readable by ``yonosplat.load_model(RUN)``). Everything else a resumed run needs -- the
optimizer moments, the step, the random generators -- goes into one torch file made of plain
tensors, numbers, strings, lists and dicts only, so it loads with ``weights_only=True`` (no
pickled code runs when a run folder from elsewhere is resumed).
"""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import torch

from ..errors import CheckpointError
from ..io.atomic import atomic_write

STATE_FILE = "training_state.pt"


def capture_rng(generator: torch.Generator) -> dict:
    """The generators a training step draws from, as plain tensors."""
    np_state = np.random.get_state()
    state = {
        "train_generator": generator.get_state(),
        "torch": torch.get_rng_state(),
        "numpy_keys": torch.from_numpy(np_state[1].astype(np.int64)),
        "numpy_pos": int(np_state[2]),
        "python": torch.tensor(random.getstate()[1], dtype=torch.int64),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def restore_rng(state: dict, generator: torch.Generator) -> None:
    generator.set_state(state["train_generator"])
    torch.set_rng_state(state["torch"])
    np.random.set_state(("MT19937", state["numpy_keys"].numpy().astype(np.uint32), state["numpy_pos"], 0, 0.0))
    random.setstate((3, tuple(int(x) for x in state["python"].tolist()), None))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda"])


def save_training_state(run_dir: Path, step: int, optimizer: torch.optim.Optimizer, generator: torch.Generator,
                        settings: dict) -> Path:
    """Write RUN/training_state.pt atomically. ``step`` counts completed optimizer steps."""
    path = Path(run_dir) / STATE_FILE
    payload = {
        "step": int(step),
        "optimizer": optimizer.state_dict(),
        "rng": capture_rng(generator),
        "settings": settings,
    }
    with atomic_write(path, "wb") as handle:
        torch.save(payload, handle)
    return path


def load_training_state(run_dir: Path) -> dict:
    """Read RUN/training_state.pt safely; errors say which file is wrong and what to do."""
    path = Path(run_dir) / STATE_FILE
    if not path.is_file():
        raise CheckpointError(
            f"--resume: {path} does not exist; the run folder has no saved training state "
            "(start without --resume, or point --out at the run to continue)"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(f"--resume: cannot read {path} ({exc}); it is corrupt or not a training state") from exc
    for key in ("step", "optimizer", "rng"):
        if key not in state:
            raise CheckpointError(f"--resume: {path} lacks '{key}'; it was not written by yonosplat train")
    return state
