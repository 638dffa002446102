"""Training-item throughput of yonosplat.data.ViewDataset (decode, crop, normalise).

    .venv/bin/python benchmarks/dataset_loading.py [--scenes 8] [--frames 24] [--items 40]

Writes synthetic scenes (smooth random images, orbit cameras) as RE10K chunks (PNG and
JPEG) and as nerfstudio folders in a temporary folder, then times ``dataset[i]`` in this
process (no workers) for 2-8 context views + 4 targets at 224x224. Results go to
benchmarks/results/dataset_loading.json with the load average (the machine is shared).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from yonosplat.data import nerfstudio, re10k
from yonosplat.data.dataset import SamplingConfig, ViewDataset

RESULTS = Path(__file__).resolve().parent / "results" / "dataset_loading.json"


def orbit(frames: int) -> np.ndarray:
    poses = []
    for a in np.linspace(0, np.pi / 2, frames):
        eye = np.array([3 * np.cos(a), 3 * np.sin(a), 1.0])
        forward = -eye / np.linalg.norm(eye)
        right = np.cross(forward, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        pose = np.eye(4)
        pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, np.cross(forward, right), forward, eye
        poses.append(pose)
    return np.stack(poses)


def make_data(root: Path, scenes: int, frames: int, size: int, fmt: str) -> None:
    rng = np.random.default_rng(0)
    k = np.array([[size * 0.8, 0, size / 2], [0, size * 0.8, size / 2], [0, 0, 1.0]])
    k_norm = np.repeat((k * np.array([[1 / size], [1 / size], [1]]))[None], frames, 0)
    examples = []
    for s in range(scenes):
        noise = rng.random((frames, size // 8, size // 8, 3)).astype(np.float32)
        images = [(cv2.resize(n, (size, size), interpolation=cv2.INTER_CUBIC).clip(0, 1) * 255).astype(np.uint8)
                  for n in noise]
        examples.append(re10k.make_example(f"scene{s}", images, orbit(frames), k_norm, fmt=fmt))
        if fmt == "png":
            nerfstudio.write_scene(root / "ns" / f"scene{s}", images, orbit(frames), k)
    re10k.write_chunk(root / fmt / "000000.torch", examples)


def time_items(path: Path, items: int) -> dict:
    dataset = ViewDataset(path, SamplingConfig(image_size=(224, 224), min_context=2, max_context=8))
    dataset[0]  # chunk load and first decode
    started = time.perf_counter()
    views = 0
    for i in range(items):
        sample = dataset[i % len(dataset)]
        views += sample["context_images"].shape[0] + sample["target_images"].shape[0]
    seconds = time.perf_counter() - started
    return {"seconds_per_item": round(seconds / items, 4), "seconds_per_view": round(seconds / views, 5),
            "mean_views_per_item": round(views / items, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=8)
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--items", type=int, default=40)
    args = parser.parse_args()
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for fmt in ("png", "jpeg"):
            make_data(root, args.scenes, args.frames, 224, fmt)
        for name, path in (("re10k_png", root / "png"), ("re10k_jpeg", root / "jpeg"), ("nerfstudio_png", root / "ns")):
            rows[name] = time_items(path, args.items)
            print(name, rows[name], flush=True)
    result = {"benchmark": "dataset_loading", "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
              "cpu_cores": os.cpu_count(), "load_average": round(os.getloadavg()[0], 2),
              "settings": {"size": 224, "context": "2-8", "targets": 4, "workers": 0}, "rows": rows}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    tmp_path = RESULTS.with_suffix(".json.tmp")
    tmp_path.write_text(json.dumps(result, indent=1))
    os.replace(tmp_path, RESULTS)
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
