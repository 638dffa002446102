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

from .errors import CheckpointError, InputError
from .io.atomic import atomic_write
from .io.checks import read_input_file, system_read_error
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
        document = json.loads(read_input_file(config_path, "a yonosplat config (.json)").decode("utf-8"))
        if not isinstance(document, dict):
            raise ValueError(f"it holds a JSON {type(document).__name__}, not an object")
        if document.get("format") != FORMAT_NAME:
            raise ValueError(f"format is {document.get('format')!r}, expected {FORMAT_NAME!r}")
        if int(document.get("version", 0)) > FORMAT_VERSION:
            raise ValueError(f"written by a newer yonosplat (format version {document['version']})")
        meta = document.get("meta", {})
        if not isinstance(meta, dict):
            raise ValueError(f"meta must be an object, got {type(meta).__name__}")
        return ModelConfig.from_dict(document["config"]), dict(meta)
    except InputError as exc:  # the file cannot be read at all
        raise CheckpointError(str(exc)) from None
    except RecursionError:
        raise CheckpointError(f"{config_path}: not a valid yonosplat config (JSON nested too deeply)") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{config_path}: not a valid yonosplat config ({exc})") from None


def _load_safetensors(path: Path) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        denied = system_read_error(path, exc, "a .safetensors checkpoint")
        if denied is not None:
            raise CheckpointError(str(denied)) from None
        raise CheckpointError(f"{path}: cannot read tensors ({exc}); the file may be truncated or corrupt") from None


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
        denied = system_read_error(path, exc, "a checkpoint")
        if denied is not None:
            raise CheckpointError(str(denied)) from None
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

# Numbered blocks of the tensors -> the config field that says how many there are.
_BLOCK_COUNTS = (("encoder_depth", "backbone.encoder.blocks."), ("decoder_depth", "backbone.decoder."),
                 ("head_depth", "point_decoder.blocks."))
_PATCH_EMBED = "backbone.encoder.patch_embed.proj.weight"


def check_config_against_tensors(config: ModelConfig, state: dict[str, torch.Tensor], source: str) -> None:
    """Before the network is built: the depths, width and patch size the config claims are
    those of the tensors (a config that lies would otherwise build a network of its size)."""
    for field, prefix in _BLOCK_COUNTS:
        numbers = {key[len(prefix):].split(".", 1)[0] for key in state if key.startswith(prefix)}
        found = len({n for n in numbers if n.isdigit()})
        if found and found != getattr(config, field):
            raise CheckpointError(f"{source}: its config says {field} {getattr(config, field)}, but its tensors "
                                  f"hold {found} such blocks; the config does not belong to these tensors")
    patch = state.get(_PATCH_EMBED)
    wanted = (config.embed_dim, 3, config.patch_size, config.patch_size)
    if patch is not None and tuple(patch.shape) != wanted:
        raise CheckpointError(f"{source}: its config says embed_dim {config.embed_dim} and patch_size "
                              f"{config.patch_size}, but {_PATCH_EMBED} is {tuple(patch.shape)}; the config "
                              f"does not belong to these tensors")


def check_state_dict(model: YoNoSplat, state: dict[str, torch.Tensor], source: str) -> None:
    """Raise CheckpointError naming the first missing, unexpected or mis-shaped tensors."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    misshaped = [f"{k} {tuple(state[k].shape)} (model: {tuple(v.shape)})"
                 for k, v in expected.items() if k in state and state[k].shape != v.shape]
    mistyped = [f"{k} {state[k].dtype} (model: {v.dtype})" for k, v in expected.items()
                if k in state and state[k].dtype.is_floating_point != v.dtype.is_floating_point]
    problems = []
    for label, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped),
                         ("of another number type", mistyped)):
        if items:
            more = f" and {len(items) - 5} more" if len(items) > 5 else ""
            problems.append(f"{len(items)} {label}: {', '.join(items[:5])}{more}")
    if problems:
        raise CheckpointError(f"{source}: does not match the '{model.cfg.name}' network ({'; '.join(problems)}). "
                              "Is it a checkpoint of another architecture or model size?")
    non_finite = [k for k, v in state.items() if v.dtype.is_floating_point and not bool(torch.isfinite(v).all())]
    if non_finite:
        raise CheckpointError(f"{source}: {len(non_finite)} tensor(s) hold NaN or infinite values, the first "
                              f"{non_finite[0]}; the checkpoint is corrupt (or its training diverged)")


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
        check_config_against_tensors(config, state, str(path))
        meta = {"name": meta.get("name", tensors_path.stem), "trained": meta.get("trained", True), **meta,
                "source": str(tensors_path)}
    # Built on the meta device: no time or memory spent on a random initialisation that
    # the checkpoint's tensors replace anyway.
    with torch.device("meta"):
        model = YoNoSplat(config)
    check_state_dict(model, state, str(path))
    # A file stored in another float type (float16 halves the size) loads as the network's
    # float32: assign=True would keep the file's type, which the layers cannot mix.
    expected = model.state_dict()
    state = {k: v.to(expected[k].dtype) if v.is_floating_point() and v.dtype != expected[k].dtype else v
             for k, v in state.items()}
    model.load_state_dict(state, strict=True, assign=True)
    return model, meta
