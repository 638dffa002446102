"""numpy or torch: the core's maths is written once and runs on either.

Functions take numpy arrays or torch tensors and answer in the same kind. numpy inputs
are computed in float64 unless a caller asks otherwise (the file formats want exact
round trips); tensors keep their dtype and device, so autograd flows through.
"""

from __future__ import annotations

import numpy as np


def is_tensor(array) -> bool:
    return type(array).__module__.split(".")[0] == "torch"


def namespace(array):
    """The module whose functions apply to ``array``: torch for tensors, numpy otherwise."""
    if is_tensor(array):
        import torch

        return torch
    return np


def as_float(array, dtype=None):
    """A float array to compute with: numpy in float64 (or ``dtype``), a tensor as it is (or cast)."""
    if is_tensor(array):
        return array if dtype is None else array.to(dtype)
    return np.asarray(array, dtype=np.float64 if dtype is None else dtype)


def as_float64(array):
    return array.double() if is_tensor(array) else np.asarray(array, dtype=np.float64)


def constant_like(values, reference):
    """``values`` (a numpy constant) as an array of ``reference``'s kind, dtype and device."""
    if is_tensor(reference):
        import torch

        return torch.as_tensor(values, dtype=reference.dtype, device=reference.device)
    return np.asarray(values, dtype=reference.dtype)


def copy(array):
    return array.clone() if is_tensor(array) else np.array(array, copy=True)


def to_numpy(array, dtype=np.float32) -> np.ndarray:
    """A contiguous numpy copy (detached from autograd) in ``dtype``; None stays None."""
    if array is None:
        return None
    if is_tensor(array):
        array = array.detach().cpu().numpy()
    return np.ascontiguousarray(array, dtype=dtype)


def to_tensor(array, device=None, dtype=None):
    """A torch tensor on ``device`` (float32 by default for floats); tensors are moved, not copied."""
    import torch

    if dtype is None:
        dtype = torch.float32
    if not is_tensor(array):
        array = torch.as_tensor(np.ascontiguousarray(array))
    return array.to(device=device, dtype=dtype)


def to_uint8(images) -> np.ndarray:
    """Colours in [0, 1] (numpy or torch, any shape) -> uint8, rounded to the nearest level."""
    return np.round(np.clip(to_numpy(images), 0.0, 1.0) * 255.0).astype(np.uint8)
