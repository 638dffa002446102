"""This rank's stream of training batches from the --data folders (yonosplat.data).

Global batch g = step * world_size + rank: every rank reads a different batch at every
step (DistributedSampler-like sharding), every rank makes exactly one batch per step
(so no rank waits on another at the end of an epoch), and a resumed run starts from the
batch it would have read next. Batches come from the data engineer's ViewCountBatchSampler,
which gives a whole batch one context-view count; the epoch is g // batches_per_epoch.

The loop takes batches in the nested form of objective.py; `nest` converts the dataset's
flat keys (context_images, context_c2w, ...) to it.
"""

from __future__ import annotations

from typing import Iterator

from torch.utils.data import DataLoader, Dataset

from ..errors import InputError
from ..data.dataset import SamplingConfig, ViewCountBatchSampler, ViewDataset, collate

VALIDATION_VIEWS = 5  # context views of the fixed validation batch (clamped to --min/--max-views)


def sampling_config(s, image_size: tuple[int, int]) -> SamplingConfig:
    defaults = SamplingConfig()
    return SamplingConfig(
        image_size=tuple(image_size), min_context=s.min_views, max_context=s.max_views, num_targets=s.targets,
        min_frame_gap=s.min_gap if s.min_gap is not None else defaults.min_frame_gap,
        max_frame_gap=s.max_gap if s.max_gap is not None else defaults.max_frame_gap,
        flip_probability=s.flip, seed=s.seed,
    )


def nest(batch: dict) -> dict:
    """Flat dataset batch -> {"context": {...}, "target": {...}} as objective.py reads it."""
    def views(prefix: str) -> dict:
        nested = {
            "image": batch[f"{prefix}_images"],
            "extrinsics": batch[f"{prefix}_c2w"],
            "intrinsics": batch[f"{prefix}_K"],
            "near": batch["near"][:, None].expand(-1, batch[f"{prefix}_images"].shape[1]),
            "far": batch["far"][:, None].expand(-1, batch[f"{prefix}_images"].shape[1]),
        }
        if f"{prefix}_depth" in batch:
            nested["depth"] = batch[f"{prefix}_depth"]
        return nested

    return {"context": views("context"), "target": views("target"), "key": batch.get("key")}


class _EpochItems(Dataset):
    """Items addressed as (epoch, scene, views): each worker's copy of the dataset then draws
    the right epoch's views without being told about epochs separately."""

    def __init__(self, dataset: ViewDataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, item):
        epoch, index, views = item
        self.dataset.set_epoch(epoch)
        return self.dataset[(index, views)]


def rank_batches(sampler: ViewCountBatchSampler, rank: int, world_size: int, global_index: int) -> Iterator[list]:
    """Endless [(epoch, scene, views), ...] batches of ``rank`` from global batch ``global_index`` on."""
    per_epoch = len(sampler)
    while True:
        epoch, offset = divmod(global_index, per_epoch)
        sampler.set_epoch(epoch)
        planned = list(sampler)
        for batch in planned[offset::world_size]:  # this rank's share: offset, offset + world_size, ...
            yield [(epoch, index, views) for index, views in batch]
            global_index += world_size


def batches_from_folders(s, image_size: tuple[int, int], rank: int, world_size: int, start_step: int) -> Iterator[dict]:
    """Endless batches for ``rank``, starting at ``start_step``. The folders are read now
    (bad --data fails before any training starts); batches are loaded on demand, by
    ``s.workers`` processes when asked for."""
    dataset = ViewDataset(s.data, sampling_config(s, image_size), split="train")
    sampler = ViewCountBatchSampler(len(dataset), s.batch_size, s.min_views, s.max_views, seed=s.seed, shuffle=True)
    plan = rank_batches(sampler, rank, world_size, start_step * world_size + rank)
    loader = DataLoader(_EpochItems(dataset), batch_sampler=plan, collate_fn=collate, num_workers=s.workers,
                        persistent_workers=False)
    return (nest(batch) for batch in loader)


def validation_batch(s, image_size: tuple[int, int]) -> dict:
    """A fixed batch for the validation grid: the held-out split when the data has one,
    otherwise the first training scene; epoch 0, so every run and resume sees the same."""
    config = sampling_config(s, image_size)
    config.flip_probability = 0.0
    try:
        dataset = ViewDataset(s.data, config, split="test")
    except InputError:
        dataset = ViewDataset(s.data, config, split="train")
    views = min(s.max_views, max(s.min_views, VALIDATION_VIEWS))
    return nest(collate([dataset[(0, views)]]))
