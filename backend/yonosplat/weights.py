"""The authors' released weights: where they live on disk and how to fetch them.

Files come from the Hugging Face repository ``botaoye/YoNoSplat`` (CC BY-NC 4.0, derived
from Pi3). Only 224x224 models are released.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

from .errors import CheckpointError, InputError

HF_REPO = "botaoye/YoNoSplat"
OFFICIAL_FILES = {
    "re10k": "re10k_224x224_ctx2to32.ckpt",
    "dl3dv": "dl3dv_224x224_ctx2to32.ckpt",
}


def weights_dir() -> Path:
    """$YONOSPLAT_HOME/weights, default ~/.cache/yonosplat/weights."""
    home = os.environ.get("YONOSPLAT_HOME") or Path.home() / ".cache" / "yonosplat"
    return Path(home) / "weights"


DEFAULT_MODEL = Path(__file__).parent / "weights" / "default.safetensors"  # the bundled model


def default_checkpoint() -> Path | None:
    """What ``load_model()`` without a checkpoint or preset loads: the official weights once
    downloaded, else the bundled model (None when neither exists)."""
    return find_official() or (DEFAULT_MODEL if DEFAULT_MODEL.is_file() else None)


def find_official(name: str = "re10k", directory: str | Path | None = None) -> Path | None:
    """The path of an already downloaded official checkpoint, or None."""
    path = Path(directory or weights_dir()) / OFFICIAL_FILES[_check_name(name)]
    return path if path.is_file() else None


def _check_name(name: str) -> str:
    if name not in OFFICIAL_FILES:
        raise InputError(f"unknown official model {name!r}; choose one of {', '.join(sorted(OFFICIAL_FILES))}")
    return name


def offline_instructions(name: str, directory: Path) -> str:
    filename = OFFICIAL_FILES[name]
    return (f"download {filename} from the Hugging Face repository {HF_REPO} on a machine with internet access "
            f"and put it at {directory / filename} (or pass its path with --checkpoint)")


def download_official(name: str = "re10k", directory: str | Path | None = None,
                      progress: Callable[[str, float], None] | None = None) -> Path:
    """Fetch an official checkpoint with huggingface_hub; returns its path.

    Raises CheckpointError with instructions for a manual download when it cannot fetch.
    """
    name = _check_name(name)
    directory = Path(directory or weights_dir())
    existing = find_official(name, directory)
    if existing is not None:
        return existing
    try:
        from huggingface_hub import hf_hub_download
    except ImportError:
        raise CheckpointError("huggingface_hub is not installed; install it (pip install huggingface_hub) or "
                              + offline_instructions(name, directory)) from None
    if progress:
        progress(f"downloading {OFFICIAL_FILES[name]}", 0.0)
    directory.mkdir(parents=True, exist_ok=True)
    try:
        path = hf_hub_download(HF_REPO, OFFICIAL_FILES[name], local_dir=str(directory))
    except Exception as exc:  # network errors come in many types; all mean "could not fetch"
        raise CheckpointError(f"could not download from {HF_REPO} ({type(exc).__name__}: {exc}); "
                              + offline_instructions(name, directory)) from exc
    if progress:
        progress("downloaded", 1.0)
    return Path(path)
