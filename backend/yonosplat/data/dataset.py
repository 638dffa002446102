"""The training dataset: scenes from RE10K chunks and nerfstudio folders -> sampled,
cropped, normalised context/target views.

Each item is one scene. Sampling follows the paper's recipe (see sampling.py), then:
  * images are resized to cover the model size and centre-cropped, K adjusted
    (yonosplat.model.inputs.prepare_views);
  * poses are divided by the largest distance between CONTEXT camera centres and
    expressed relative to context view 0 (yonosplat.core.geometry.normalize_poses); targets
    go through the same transform, so they live in the same frame and scale;
  * with probability ``flip_probability`` the item is mirrored left-right (below);
  * near/far are 0.1/100 divided by the scale;
  * scenes that carry depth maps (synthetic data) also give context_depth/target_depth,
    cropped like the images and divided by the same scale.

Horizontal flip. Mirroring an image maps the continuous pixel coordinate u to W - u.
With u = fx * X / Z + cx, the mirrored image is exactly what a camera sees of a world
mirrored by F = diag(-1, 1, 1): mirror the world points P -> F P and every camera
c2w -> F' c2w F' with F' = diag(-1, 1, 1, 1); then a camera point X becomes F X, and
u' = fx * (-X) / Z + (W - cx) = W - u. So the principal point becomes cx' = W - cx
(normalised: 1 - cx), and F' c2w F' is still a rotation (det +1) and keeps view 0 the
identity and all distances, so the scale is unchanged.

Randomness: item i of epoch e uses a generator seeded by (seed, e, i) alone, so results
do not depend on worker count or order (worker-safe) and repeat exactly.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from ..errors import InputError
from ..core.geometry import invert_rigid, normalize_poses
from ..model.inputs import prepare_depths, prepare_views
from . import nerfstudio, re10k
from .sampling import sample_views
from .scenes import SceneRecord, pixel_k

MIRROR_X = np.diag([-1.0, 1.0, 1.0, 1.0])
MAX_WINDOW_TRIES = 5
COINCIDENT_CAMERAS = 1e-6  # the threshold of geometry.normalize_poses


@dataclass
class SamplingConfig:
    image_size: tuple[int, int] = (224, 224)  # (height, width) of the model input
    min_context: int = 2
    max_context: int = 8  # the paper uses up to 32; keep small for CPU training
    num_targets: int = 4
    min_frame_gap: int = 4  # frames between the first and last context view
    max_frame_gap: int = 64
    flip_probability: float = 0.5
    near: float = 0.1
    far: float = 100.0
    seed: int = 0

    def validate(self) -> None:
        if not 2 <= self.min_context <= self.max_context:
            raise InputError(f"context views: need 2 <= min ({self.min_context}) <= max ({self.max_context})")
        if self.num_targets < 1:
            raise InputError(f"num_targets must be at least 1, got {self.num_targets}")
        if not 1 <= self.min_frame_gap <= self.max_frame_gap:
            raise InputError(f"frame gap: need 1 <= min ({self.min_frame_gap}) <= max ({self.max_frame_gap})")
        if not 0.0 <= self.flip_probability <= 1.0:
            raise InputError(f"flip_probability must be in [0, 1], got {self.flip_probability}")


# ----------------------------------------------------------------- layout detection


@dataclass(frozen=True)
class SceneRef:
    """Where one scene lives: enough to load it later, in any worker."""

    layout: str  # "re10k" or "nerfstudio"
    key: str
    location: str  # the chunk file (re10k) or the scene folder (nerfstudio)


def detect_layout(path: str | os.PathLike, split: str | None = "train") -> tuple[str, Path]:
    """("re10k" | "nerfstudio", the folder holding the scenes) for a --data folder.

    Looked for in ``path/split`` first, then in ``path`` itself (a split folder given
    directly is used whatever ``split`` asks for). A make-data output folder means its
    ``re10k/`` part."""
    root = Path(path)
    if not root.is_dir():
        raise InputError(f"--data {root}: not a folder")
    if (root / "re10k").is_dir():  # a `yonosplat make-data` output folder: use its chunks
        root = root / "re10k"
    candidates = [root / split, root] if split else [root]
    for folder in candidates:
        if (folder / re10k.INDEX_FILE).is_file() or re10k.chunk_files(folder):
            return "re10k", folder
    for folder in candidates:
        if nerfstudio.scene_folders(folder):
            return "nerfstudio", folder
    raise InputError(
        f"--data {root}: no dataset found. Expected RE10K chunks (index.json and *.torch, in the folder or "
        f"its {split or 'split'}/ sub-folder) or nerfstudio scenes (transforms.json in the folder or in its sub-folders)"
    )


def list_scenes(path: str | os.PathLike, split: str | None = "train") -> list[SceneRef]:
    layout, folder = detect_layout(path, split)
    if layout == "nerfstudio":
        return [SceneRef("nerfstudio", f.name, str(f)) for f in nerfstudio.scene_folders(folder)]
    if (folder / re10k.INDEX_FILE).is_file():
        mapping = re10k.read_index(folder)
        refs = [SceneRef("re10k", key, str(folder / name)) for key, name in sorted(mapping.items())]
        missing = sorted({r.location for r in refs if not Path(r.location).is_file()})
        if missing:
            raise InputError(f"{folder / re10k.INDEX_FILE} names chunks that are missing: {', '.join(missing[:5])}")
        return refs
    # No index: open every chunk once to learn its keys.
    return [SceneRef("re10k", example["key"], str(chunk))
            for chunk in re10k.chunk_files(folder) for example in re10k.read_chunk(chunk)]


# ----------------------------------------------------------------- the dataset


class ViewDataset(Dataset):
    """Training items from one or more --data folders (layouts may differ per folder).

    ``dataset[i]`` samples scene i with a random context count; ``dataset[(i, v)]``
    forces v context views (see `ViewCountBatchSampler`, which gives a whole batch the
    same count so it can be stacked).
    """

    def __init__(self, paths: str | os.PathLike | Sequence[str | os.PathLike], config: SamplingConfig | None = None,
                 split: str | None = "train", cache_chunks: int = 2):
        self.config = config or SamplingConfig()
        self.config.validate()
        paths = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
        if not paths:
            raise InputError("no --data folders given")
        self.scenes = [ref for path in paths for ref in list_scenes(path, split)]
        if not self.scenes:
            raise InputError(f"no scenes in {', '.join(map(str, paths))}")
        self.epoch = 0
        self._cache_size = cache_chunks
        self._chunks: OrderedDict[str, dict[str, dict]] = OrderedDict()

    def __len__(self) -> int:
        return len(self.scenes)

    def set_epoch(self, epoch: int) -> None:
        """A new epoch draws new views; call it before each pass (each worker gets a copy)."""
        self.epoch = int(epoch)

    def load_scene(self, index: int) -> SceneRecord:
        ref = self.scenes[index]
        if ref.layout == "nerfstudio":
            return nerfstudio.read_scene(ref.location, key=ref.key)
        if ref.location not in self._chunks:  # a small per-worker cache: chunks hold several scenes
            self._chunks[ref.location] = {e["key"]: e for e in re10k.read_chunk(ref.location)}
            while len(self._chunks) > self._cache_size:
                self._chunks.popitem(last=False)
        self._chunks.move_to_end(ref.location)
        example = self._chunks[ref.location].get(ref.key)
        if example is None:
            raise InputError(f"scene {ref.key} is listed in index.json but not in its chunk {ref.location}")
        return re10k.record_from_example(example, ref.location)

    def rng_for(self, index: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([self.config.seed, self.epoch, int(index)]))

    def __getitem__(self, item) -> dict:
        index, forced_views = item if isinstance(item, tuple) else (item, None)
        cfg = self.config
        rng = self.rng_for(index)
        drawn_views = int(rng.integers(cfg.min_context, cfg.max_context + 1))  # always drawn: same stream either way
        scene = self.load_scene(index)
        if scene.num_frames < 2:
            raise InputError(f"scene {scene.key} ({scene.source}) has {scene.num_frames} frame(s); at least 2 are needed")
        centres = scene.c2w[:, :3, 3]
        for attempt in range(MAX_WINDOW_TRIES):
            context, targets = sample_views(centres, rng, forced_views or drawn_views, cfg.num_targets,
                                            cfg.min_frame_gap, cfg.max_frame_gap)
            # A window where the camera only turned has no baseline to normalise by: draw another.
            spread = np.linalg.norm(centres[context][:, None] - centres[context][None], axis=-1).max()
            if spread > COINCIDENT_CAMERAS:
                break
        flip = bool(rng.random() < cfg.flip_probability)
        return make_sample(scene, context, targets, cfg, flip)


def make_sample(scene: SceneRecord, context: np.ndarray, targets: np.ndarray, cfg: SamplingConfig,
                flip: bool) -> dict:
    """Decode, crop and normalise the chosen frames of ``scene`` into a training item."""
    height, width = cfg.image_size
    frames = np.concatenate([context, targets])
    images = scene.images(frames)
    sizes = [(im.shape[1], im.shape[0]) for im in images]
    k_pixels = [pixel_k(scene.intrinsics[f], w, h) for f, (w, h) in zip(frames, sizes)]
    names = [f"{scene.key} frame {f}" for f in frames]
    views = prepare_views(images, size=(width, height), intrinsics=k_pixels, names=names)
    pixels = torch.from_numpy(views.pixels)
    k = torch.from_numpy(views.normalized_model_intrinsics())

    c2w = torch.from_numpy(scene.c2w[frames]).double()
    n_ctx = len(context)
    try:
        context_c2w, scale = normalize_poses(c2w[:n_ctx])
    except ValueError as exc:
        raise InputError(f"scene {scene.key} ({scene.source}), frames {context.tolist()}: {exc}") from None
    # Targets through the same transform: scale the translation, then relative to context view 0.
    scaled = c2w.clone()
    scaled[:, :3, 3] /= scale
    target_c2w = invert_rigid(scaled[:1]) @ scaled[n_ctx:]
    all_c2w = torch.cat([context_c2w, target_c2w])

    if flip:
        mirror = torch.from_numpy(MIRROR_X)
        all_c2w = mirror @ all_c2w @ mirror
        pixels = pixels.flip(-1)
        k = k.clone()
        k[:, 0, 2] = 1.0 - k[:, 0, 2]

    scale_f = float(scale)
    sample = {
        "key": scene.key,
        "context_images": pixels[:n_ctx].contiguous(),
        "context_c2w": all_c2w[:n_ctx].float(),
        "context_K": k[:n_ctx].float(),
        "context_indices": torch.as_tensor(context, dtype=torch.int64),
        "target_images": pixels[n_ctx:].contiguous(),
        "target_c2w": all_c2w[n_ctx:].float(),
        "target_K": k[n_ctx:].float(),
        "target_indices": torch.as_tensor(targets, dtype=torch.int64),
        "scale": torch.tensor(scale_f, dtype=torch.float32),
        "near": torch.tensor(cfg.near / scale_f, dtype=torch.float32),
        "far": torch.tensor(cfg.far / scale_f, dtype=torch.float32),
        "flipped": torch.tensor(flip),
    }
    if scene.has_depth:
        # Same crop as the images, the same mirror, and the poses' normalisation scale. A map
        # may be smaller than its image (phone captures' are) but must frame the same view.
        maps = scene.depths(frames)
        for frame, depth_map, (image_w, image_h) in zip(frames, maps, sizes):
            if abs(depth_map.shape[1] / depth_map.shape[0] - image_w / image_h) > 0.01 * image_w / image_h:
                raise InputError(f"scene {scene.key} ({scene.source}), frame {frame}: depth map "
                                 f"{depth_map.shape[1]}x{depth_map.shape[0]} does not have the aspect ratio of its "
                                 f"{image_w}x{image_h} image")
        depth = torch.from_numpy(prepare_depths(maps, size=(width, height))) / scale_f
        if flip:
            depth = depth.flip(-1)
        sample["context_depth"] = depth[:n_ctx].contiguous()
        sample["target_depth"] = depth[n_ctx:].contiguous()
    return sample


# ----------------------------------------------------------------- batching


def collate(samples: list[dict]) -> dict:
    """Stack items into a batch (a leading B axis). Items in one batch must share their
    context count: use batch size 1, or `ViewCountBatchSampler` for larger batches."""
    counts = {s["context_images"].shape[0] for s in samples}
    if len(counts) > 1:
        raise InputError(
            f"a batch mixes context view counts {sorted(counts)}; use batch size 1 or ViewCountBatchSampler"
        )
    batch = {"key": [s["key"] for s in samples]}
    for name in samples[0]:
        # Depth maps only when every scene of the batch has them (folders may differ).
        if name != "key" and all(name in s for s in samples):
            batch[name] = torch.stack([s[name] for s in samples])
    return batch


class ViewCountBatchSampler(Sampler):
    """Batches of (scene index, context count) pairs with one count per batch, drawn in
    [min_context, max_context]; scenes shuffled per epoch. Seeded by (seed, epoch)."""

    def __init__(self, num_scenes: int, batch_size: int, min_context: int, max_context: int,
                 seed: int = 0, shuffle: bool = True, drop_last: bool = False):
        self.num_scenes, self.batch_size = num_scenes, batch_size
        self.min_context, self.max_context = min_context, max_context
        self.seed, self.shuffle, self.drop_last = seed, shuffle, drop_last
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch, 0x5A4D]))
        order = rng.permutation(self.num_scenes) if self.shuffle else np.arange(self.num_scenes)
        for start in range(0, self.num_scenes, self.batch_size):
            members = order[start:start + self.batch_size]
            if self.drop_last and len(members) < self.batch_size:
                return
            views = int(rng.integers(self.min_context, self.max_context + 1))
            yield [(int(i), views) for i in members]

    def __len__(self) -> int:
        full, rest = divmod(self.num_scenes, self.batch_size)
        return full if self.drop_last or not rest else full + 1
