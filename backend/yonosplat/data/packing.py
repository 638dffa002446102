"""Packing finished render folders into training datasets: what `yonosplat make-data` writes.

    OUT/re10k/{train,test}/NNNNNN.torch + index.json    (RE10K chunks, with `depths`)
    OUT/nerfstudio/{train,test}/<scene>/transforms.json + images/ + depth/

A render folder (yonosplat_datagen's output) holds cameras.json, the frames and, from
Blender 5.0, a depth map per frame. Every file is written atomically and a chunk is
written only when complete, so an interrupted run leaves OUT consistent.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from ..errors import InputError


def read_depth_maps(folder: Path, meta: dict) -> np.ndarray | None:
    """The render folder's depth maps (F, H, W), or None when it has none (Blender before 5.0
    renders no depth pass, see yonosplat_datagen/render.py)."""
    names = meta.get("depths") or []
    if not names:
        return None
    try:
        maps = [np.load(folder / name, allow_pickle=False) for name in names]
    except (OSError, ValueError) as exc:
        raise InputError(f"render folder {folder}: a depth map cannot be read ({exc}); delete the folder to "
                         "render the scene again") from None
    expected = (meta["height"], meta["width"])
    if len(maps) != len(meta["frames"]) or any(m.shape != expected for m in maps):
        raise InputError(f"render folder {folder}: {len(maps)} depth maps of shapes {sorted({m.shape for m in maps})} "
                         f"for {len(meta['frames'])} frames of {expected[1]}x{expected[0]}; delete the folder to render "
                         "the scene again")
    return np.stack(maps)


class ScenePacker:
    """Turns finished render folders into RE10K chunks and nerfstudio scenes."""

    def __init__(self, out: Path, formats, chunk_size: int, image_format: str):
        from . import re10k

        self.out, self.formats, self.chunk_size, self.image_format = out, formats, chunk_size, image_format
        self.index: dict[str, dict[str, str]] = {}
        self.pending: dict[str, list[dict]] = {"train": [], "test": []}
        self.next_chunk: dict[str, int] = {}
        for split in ("train", "test"):
            folder = out / "re10k" / split
            self.index[split] = re10k.read_index(folder) if (folder / re10k.INDEX_FILE).is_file() else {}
            numbers = [int(p.stem) for p in re10k.chunk_files(folder) if p.stem.isdigit()]
            self.next_chunk[split] = max(numbers, default=-1) + 1

    def has(self, key: str, split: str) -> bool:
        present = []
        if "re10k" in self.formats:
            present.append(key in self.index[split])
        if "nerfstudio" in self.formats:
            present.append((self.out / "nerfstudio" / split / key / "transforms.json").is_file())
        return all(present)

    def add(self, folder: Path, split: str) -> None:
        from . import nerfstudio, re10k
        from .scenes import normalized_k

        meta = json.loads((folder / "cameras.json").read_text())
        key, width, height = meta["key"], meta["width"], meta["height"]
        k = np.asarray(meta["K"], dtype=np.float64)
        c2w = np.asarray(meta["c2w_opencv"], dtype=np.float64)
        encoded = [(folder / name).read_bytes() for name in meta["frames"]]
        depths = read_depth_maps(folder, meta)
        if "nerfstudio" in self.formats:
            final = self.out / "nerfstudio" / split / key
            partial = final.with_name(f".{key}.partial")
            shutil.rmtree(partial, ignore_errors=True)
            nerfstudio.write_scene(partial, encoded, c2w, k, image_names=meta["frames"], depths=depths)
            shutil.rmtree(final, ignore_errors=True)
            os.replace(partial, final)  # the scene folder appears complete or not at all
        if "re10k" in self.formats and key not in self.index[split]:
            if self.image_format == "jpeg":
                encoded = [re10k.encode_image(re10k.decode_image(data, key), "jpeg") for data in encoded]
            k_norm = np.repeat(normalized_k(k[0, 0], k[1, 1], k[0, 2], k[1, 2], width, height)[None], len(c2w), 0)
            self.pending[split].append(re10k.make_example(key, encoded, c2w, k_norm, depths=depths,
                                                          url=f"synthetic:{meta['kind']}-{meta['path']}"))
            if len(self.pending[split]) >= self.chunk_size:
                self._write_chunk(split)

    def remove_partial(self) -> None:
        """Drop scene folders that an interruption left half-written."""
        for partial in (self.out / "nerfstudio").glob("*/.*.partial"):
            shutil.rmtree(partial, ignore_errors=True)

    def flush(self) -> None:
        for split in ("train", "test"):
            if self.pending[split]:
                self._write_chunk(split)

    def _write_chunk(self, split: str) -> None:
        from . import re10k

        folder = self.out / "re10k" / split
        name = f"{self.next_chunk[split]:06d}{re10k.CHUNK_SUFFIX}"
        re10k.write_chunk(folder / name, self.pending[split])
        for example in self.pending[split]:
            self.index[split][example["key"]] = name
        re10k.write_index(folder, self.index[split])  # after the chunk: the index never names a missing file
        self.next_chunk[split] += 1
        self.pending[split] = []
