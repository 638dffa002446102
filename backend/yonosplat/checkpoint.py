"""Model checkpoints: the project's own format and the authors' released Lightning files.

Our format is a pair of files, ``NAME.safetensors`` (tensors) and ``NAME.json``
(``{"format": "yonosplat", "version": 1, "config": {...}, "meta": {...}}``), or a folder
holding ``model.safetensors`` and ``config.json``. Nothing in it can execute code.

The official ``.ckpt`` files are pickles. They are read with a restricted unpickler that
rebuilds tensors and plain containers and turns every other object into an inert
placeholder, so no code from the file runs; full unpickling happens only when the caller
opts in with ``trust=True``.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path
from typing import Any

import torch

from .errors import CheckpointError
from .io.atomic import atomic_write
from .model import ModelConfig, YoNoSplat, get_preset

FORMAT_NAME = "yonosplat"
FORMAT_VERSION = 1
OFFICIAL_PREFIX = "encoder."


# -- our format -------------------------------------------------------------------------

def _pair_paths(path: Path) -> tuple[Path, Path]:
    if path.suffix == ".safetensors":
        run_config = path.parent / "config.json"
        if path.name == "model.safetensors" and not path.with_suffix(".json").exists() and run_config.is_file():
            return path, run_config  # a training run folder's weights, named directly
        return path, path.with_suffix(".json")
    if path.suffix == ".json":
        return path.with_suffix(".safetensors"), path
    return path / "model.safetensors", path / "config.json"  # a folder


def save_checkpoint(model: YoNoSplat, path: str | Path, meta: dict[str, Any] | None = None) -> Path:
    """Write ``model`` as safetensors + JSON config; returns the .safetensors path.

    ``path`` is either ``something.safetensors`` or a folder.
    """
    from safetensors.torch import save

    tensors_path, config_path = _pair_paths(Path(path))
    state = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    with atomic_write(tensors_path) as handle:
        handle.write(save(state, metadata={"format": FORMAT_NAME}))
    document = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "config": model.cfg.to_dict(), "meta": meta or {}}
    with atomic_write(config_path, "w") as handle:
        json.dump(document, handle, indent=2)
    return tensors_path


def read_config(path: str | Path) -> tuple[ModelConfig, dict[str, Any]]:
    """The config and meta of one of our checkpoints, without loading tensors."""
    _, config_path = _pair_paths(Path(path))
    if not config_path.is_file():
        raise CheckpointError(f"{path}: no config file {config_path.name} beside it; our checkpoints are "
                              "NAME.safetensors + NAME.json (written by yonosplat.checkpoint.save_checkpoint)")
    try:
        document = json.loads(config_path.read_text())
        if document.get("format") != FORMAT_NAME:
            raise ValueError(f"format is {document.get('format')!r}, expected {FORMAT_NAME!r}")
        if int(document.get("version", 0)) > FORMAT_VERSION:
            raise ValueError(f"written by a newer yonosplat (format version {document['version']})")
        return ModelConfig.from_dict(document["config"]), dict(document.get("meta", {}))
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{config_path}: not a valid yonosplat config ({exc})") from exc


def _load_safetensors(path: Path) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: cannot read tensors ({exc}); the file may be truncated or corrupt") from exc


# -- official Lightning checkpoints ------------------------------------------------------

class _Inert:
    """Stands in for any object in a pickle that is not a tensor or a plain container."""

    def __init__(self, *args, **kwargs):
        self.args = args

    def __setstate__(self, state):
        self.state = state

    def __call__(self, *args, **kwargs):
        return _Inert(*args)


_ALLOWED_GLOBALS = {
    ("collections", "OrderedDict"),
    ("torch._utils", "_rebuild_tensor_v2"),
    ("torch._utils", "_rebuild_parameter"),
    ("torch._utils", "_rebuild_parameter_with_state"),
    ("torch", "Size"),
    ("torch", "device"),
    ("torch", "dtype"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "slice"),
    ("builtins", "complex"),
}
_STORAGE_SUFFIX = "Storage"


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) in _ALLOWED_GLOBALS or (module == "torch" and name.endswith(_STORAGE_SUFFIX)):
            return super().find_class(module, name)
        if module == "torch" and name in {"float32", "float16", "bfloat16", "float64", "int64", "int32", "uint8", "bool"}:
            return getattr(torch, name)
        return _Inert  # anything else: never imported, never run


class _RestrictedPickleModule:
    Unpickler = _RestrictedUnpickler
    load = staticmethod(lambda f, **kw: _RestrictedUnpickler(f, **kw).load())
    __name__ = "yonosplat_restricted_pickle"


def _load_pickle(path: Path, trust: bool) -> Any:
    try:
        if trust:
            return torch.load(path, map_location="cpu", weights_only=False)
        return torch.load(path, map_location="cpu", weights_only=False, pickle_module=_RestrictedPickleModule)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError, AttributeError) as exc:
        raise CheckpointError(f"{path}: cannot read checkpoint ({exc}); the file may be truncated or "
                              "not a PyTorch checkpoint") from exc


def official_state_dict(raw: Any, path: Path) -> dict[str, torch.Tensor]:
    """Model tensors of a Lightning checkpoint: ``state_dict`` entries under ``encoder.``."""
    state = raw.get("state_dict", raw) if isinstance(raw, dict) else None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: no 'state_dict' in this checkpoint; expected a YoNoSplat Lightning .ckpt")
    tensors = {k[len(OFFICIAL_PREFIX):]: v for k, v in state.items() if k.startswith(OFFICIAL_PREFIX)
               and isinstance(v, torch.Tensor)}
    if not tensors:
        raise CheckpointError(f"{path}: no tensors under '{OFFICIAL_PREFIX}'; this is not a YoNoSplat checkpoint")
    return tensors


# -- loading ---------------------------------------------------------------------------

def check_state_dict(model: YoNoSplat, state: dict[str, torch.Tensor], source: str) -> None:
    """Raise CheckpointError naming the first missing, unexpected or mis-shaped tensors."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    misshaped = [f"{k} {tuple(state[k].shape)} (model: {tuple(v.shape)})"
                 for k, v in expected.items() if k in state and state[k].shape != v.shape]
    problems = []
    for label, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped)):
        if items:
            more = f" and {len(items) - 5} more" if len(items) > 5 else ""
            problems.append(f"{len(items)} {label}: {', '.join(items[:5])}{more}")
    if problems:
        raise CheckpointError(f"{source}: does not match the '{model.cfg.name}' network ({'; '.join(problems)}). "
                              "Is it a checkpoint of another architecture or model size?")


def load_checkpoint(path: str | Path, trust: bool = False, preset: str = "official") -> tuple[YoNoSplat, dict[str, Any]]:
    """Build the network a checkpoint describes and load its tensors strictly (on CPU).

    Returns (model, meta). Accepts our format (file pair or folder) and official ``.ckpt``
    files, which carry no config: they are built as ``preset`` (the released layout unless
    told otherwise). ``trust=True`` allows full unpickling of ``.ckpt`` files.
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint file or folder")
    if path.suffix in {".ckpt", ".pt", ".pth"}:
        state = official_state_dict(_load_pickle(path, trust), path)
        config = get_preset(preset)
        meta = {"name": f"official YoNoSplat ({path.name})", "trained": True, "source": str(path)}
    else:
        tensors_path, _ = _pair_paths(path)
        config, meta = read_config(path)
        state = _load_safetensors(tensors_path)
        meta = {"name": meta.get("name", tensors_path.stem), "trained": meta.get("trained", True), **meta,
                "source": str(tensors_path)}
    # Built on the meta device: no time or memory spent on a random initialisation that
    # the checkpoint's tensors replace anyway.
    with torch.device("meta"):
        model = YoNoSplat(config)
    check_state_dict(model, state, str(path))
    model.load_state_dict(state, strict=True, assign=True)
    return model, meta
