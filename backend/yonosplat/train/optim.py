"""AdamW with two learning rates: the heads at the base rate, the pretrained parts (the
backbone's encoder and decoder) at ``backbone_lr_mult`` times it.

The network may say which parameters are pretrained through ``param_groups()``; otherwise
every parameter whose name starts with ``backbone.`` counts as pretrained.
"""

from __future__ import annotations

from typing import Iterable

import torch
from torch import nn

BETAS = (0.9, 0.95)


def split_parameters(model: nn.Module) -> tuple[list[nn.Parameter], list[nn.Parameter]]:
    """(pretrained parameters, head parameters), each trainable parameter exactly once."""
    if hasattr(model, "param_groups") and callable(model.param_groups):
        pretrained, heads = _split_from_model_groups(model.param_groups())
    else:
        pretrained, heads = [], []
        for name, param in model.named_parameters():
            (pretrained if name.startswith("backbone.") else heads).append(param)
    pretrained = [p for p in pretrained if p.requires_grad]
    heads = [p for p in heads if p.requires_grad]
    seen = {id(p) for p in pretrained}
    if any(id(p) in seen for p in heads):
        raise ValueError("param_groups() lists a parameter in both the pretrained and the head group")
    missing = [n for n, p in model.named_parameters() if p.requires_grad and id(p) not in seen | {id(q) for q in heads}]
    if missing:
        raise ValueError(f"param_groups() leaves trainable parameters out of every group: {missing[:5]}")
    return pretrained, heads


def _is_pretrained_name(name: str) -> bool:
    return any(word in name.lower() for word in ("backbone", "encoder", "decoder", "pretrained"))


def _split_from_model_groups(groups) -> tuple[list, list]:
    """Accept either {name: params} or [{"params": ..., "name"/"lr_mult"/"pretrained": ...}]."""
    pretrained: list = []
    heads: list = []
    if isinstance(groups, dict):
        items: Iterable = [{"name": name, "params": params} for name, params in groups.items()]
    else:
        items = groups
    for group in items:
        params = list(group["params"])
        if "pretrained" in group:
            is_pretrained = bool(group["pretrained"])
        elif "lr_mult" in group or "lr_scale" in group:
            is_pretrained = float(group.get("lr_mult", group.get("lr_scale"))) < 1.0
        else:
            is_pretrained = _is_pretrained_name(str(group.get("name", "")))
        (pretrained if is_pretrained else heads).extend(params)
    return pretrained, heads


def build_optimizer(model: nn.Module, lr: float, backbone_lr_mult: float, weight_decay: float) -> torch.optim.AdamW:
    """AdamW whose groups carry ``base_lr`` so the schedule can rescale them every step."""
    pretrained, heads = split_parameters(model)
    groups = []
    if heads:
        groups.append({"params": heads, "lr": lr, "base_lr": lr, "name": "heads"})
    if pretrained:
        groups.append({"params": pretrained, "lr": lr * backbone_lr_mult, "base_lr": lr * backbone_lr_mult, "name": "pretrained"})
    if not groups:
        raise ValueError("the model has no trainable parameters")
    return torch.optim.AdamW(groups, lr=lr, betas=BETAS, weight_decay=weight_decay)


def set_learning_rate(optimizer: torch.optim.Optimizer, factor: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = group["base_lr"] * factor
