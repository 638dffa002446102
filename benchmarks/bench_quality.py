"""Quality of a model on held-out generated scenes, next to the untrained network and two
simple baselines (the model card's figures).

    .venv/bin/python benchmarks/bench_quality.py --data DATA --checkpoint CKPT [--views 5]

For each test scene: 5 context views spread over the clip and 4 targets between them.
  * novel views with given poses and intrinsics: PSNR/SSIM of the targets;
  * pose-free: relative pose AUC@5/10/20 (each context view against view 0);
  * baselines: copying the nearest context frame (by camera distance) for each target,
    and OpenCV SIFT + essential matrix (with the true intrinsics) for the poses.
Writes benchmarks/results/quality.json and quality.md.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch

RESULTS = Path(__file__).parent / "results"


def make_index(data: Path, views: int, targets: int) -> dict:
    from yonosplat.data import re10k

    index = {}
    for record in re10k.iter_scenes(data, "test"):
        frames = record.num_frames
        context = np.linspace(0, frames - 1, views).round().astype(int).tolist()
        between = [(a + b) // 2 for a, b in zip(context[:-1], context[1:])][:targets]
        index[record.key] = {"context": context, "target": between}
    return index


def scene_records(data: Path) -> dict:
    from yonosplat.data import re10k

    return {r.key: r for r in re10k.iter_scenes(data, "test")}


def copy_baseline(records: dict, index: dict) -> float:
    from yonosplat.evaluation.metrics import psnr, to_batch

    scores = []
    for key, views in index.items():
        record = records[key]
        images, c2w = record_images(record), record_poses(record)
        per_scene = []
        for t in views["target"]:
            nearest = min(views["context"], key=lambda c: np.linalg.norm(c2w[c][:3, 3] - c2w[t][:3, 3]))
            per_scene.append(float(psnr(to_batch(images[nearest]), to_batch(images[t]))))
        scores.append(np.mean(per_scene))
    return float(np.mean(scores))


def sift_baseline(records: dict, index: dict) -> dict:
    from yonosplat.evaluation.pose import pose_auc, pose_errors

    sift = cv2.SIFT_create()
    errors = []
    for key, views in index.items():
        record = records[key]
        images, c2w, K = record_images(record), record_poses(record), record_K(record)
        ctx = views["context"]
        gray = [cv2.cvtColor(images[i], cv2.COLOR_RGB2GRAY) for i in ctx]
        feats = [sift.detectAndCompute(g, None) for g in gray]
        pred = [np.eye(4)]
        for j in range(1, len(ctx)):
            pred.append(_sift_relative(feats[0], feats[j], K[ctx[0]], images[0].shape) )
        gt = np.stack([c2w[i] for i in ctx])
        gt = np.linalg.inv(gt[0]) @ gt
        errors.extend(pose_errors(np.stack(pred), gt)["error"].tolist())
    return pose_auc(errors)


def _sift_relative(a, b, K_norm, shape) -> np.ndarray:
    """c2w of camera b in camera a's frame (unit baseline), identity on failure."""
    (kp_a, des_a), (kp_b, des_b) = a, b
    pose = np.eye(4)
    if des_a is None or des_b is None or len(kp_a) < 8 or len(kp_b) < 8:
        pose[:3, 3] = [0, 0, 0]
        return pose
    matches = cv2.BFMatcher().knnMatch(des_a, des_b, k=2)
    good = [m for m, n in (pair for pair in matches if len(pair) == 2) if m.distance < 0.8 * n.distance]
    if len(good) < 8:
        return pose
    pa = np.float64([kp_a[m.queryIdx].pt for m in good])
    pb = np.float64([kp_b[m.trainIdx].pt for m in good])
    K = np.array(K_norm, dtype=np.float64)
    K[0] *= shape[1]
    K[1] *= shape[0]
    E, mask = cv2.findEssentialMat(pa, pb, K, method=cv2.RANSAC, prob=0.999, threshold=1.0)
    if E is None or E.shape != (3, 3):
        return pose
    _, R, t, _ = cv2.recoverPose(E, pa, pb, K, mask=mask)
    # recoverPose gives x_b = R x_a + t: the pose of b in a's frame is its inverse.
    w2c_b = np.eye(4)
    w2c_b[:3, :3], w2c_b[:3, 3] = R, t[:, 0]
    return np.linalg.inv(w2c_b)


def record_images(record):
    return record.images(range(record.num_frames))


def record_poses(record):
    return np.asarray(record.c2w, dtype=np.float64)


def record_K(record):
    return np.asarray(record.intrinsics, dtype=np.float64)


def evaluate_model(model, data: Path, index_path: Path, out: Path, pose_free: bool) -> dict:
    from yonosplat.evaluation.novel_views import EvalSettings, run_evaluation

    settings = EvalSettings(pose_free=pose_free, given_intrinsics=True, align_steps=0 if pose_free else 100)
    return run_evaluation(model, data, index_path, out, settings)["mean"]


def main() -> None:
    import yonosplat

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--untrained-preset", default="small")
    parser.add_argument("--views", type=int, default=5)
    parser.add_argument("--targets", type=int, default=4)
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument("--work", type=Path, default=Path("out/bench_quality"))
    args = parser.parse_args()
    torch.set_num_threads(max(1, torch.get_num_threads()))

    args.work.mkdir(parents=True, exist_ok=True)
    index = make_index(args.data, args.views, args.targets)
    if args.limit:
        index = dict(list(index.items())[: args.limit])
    index_path = args.work / "index.json"
    index_path.write_text(json.dumps(index))
    records = scene_records(args.data)

    rows = {}
    started = time.perf_counter()
    rows["copy nearest context frame"] = {"psnr": copy_baseline(records, index)}
    rows["SIFT + essential matrix"] = sift_baseline(records, index)
    models = {"trained": yonosplat.load_model(args.checkpoint, device="cpu")}
    import dataclasses
    from yonosplat.model import YoNoSplat, get_preset

    trained_cfg = models["trained"].cfg
    torch.manual_seed(0)
    untrained = YoNoSplat(dataclasses.replace(get_preset(args.untrained_preset), image_size=trained_cfg.image_size)).eval()
    untrained.info = {"name": f"untrained {args.untrained_preset}", "trained": False}
    models["untrained"] = untrained
    for name, model in models.items():
        given = evaluate_model(model, args.data, index_path, args.work / f"{name}_posed", pose_free=False)
        free = evaluate_model(model, args.data, index_path, args.work / f"{name}_posefree", pose_free=True)
        rows[f"{name} network ({model.info['name']})"] = {
            "psnr": given["psnr"], "ssim": given["ssim"],
            **{k: free[k] for k in ("auc@5", "auc@10", "auc@20")},
        }
    document = {"data": str(args.data), "scenes": len(index), "context_views": args.views, "targets": args.targets,
                "image_size": list(trained_cfg.image_size), "rows": rows,
                "seconds": time.perf_counter() - started, "torch_threads": torch.get_num_threads()}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "quality.json").write_text(json.dumps(document, indent=2))
    lines = [f"# Quality on {len(index)} held-out scenes ({args.data.name}), {args.views} context views, "
             f"{args.targets} targets, {trained_cfg.image_size[1]}x{trained_cfg.image_size[0]}", "",
             "| method | PSNR (given poses) | SSIM | AUC@5 | AUC@10 | AUC@20 (pose-free) |", "|---|---|---|---|---|---|"]
    fmt = lambda v, d=3: "-" if v is None else f"{v:.{d}f}"
    for name, r in rows.items():
        lines.append(f"| {name} | {fmt(r.get('psnr'), 2)} | {fmt(r.get('ssim'))} | {fmt(r.get('auc@5'))} | "
                     f"{fmt(r.get('auc@10'))} | {fmt(r.get('auc@20'))} |")
    (RESULTS / "quality.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
