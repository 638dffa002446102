"""Blender 5.3's native Gaussian splats against the add-on's, side by side in one run.

1. Build speed: a 1M-splat PLY (SH degree 3) turned into a native GAUSSIAN_SPLAT object
   by the add-on (yonosplat.io.ply.read_ply + build_native_splat_object, what Import
   PLY does) and by Blender's own `wm.ply_import`, alternating, median of 3 each.
2. Look: a real reconstruction (the demo's six sample photos, default model) rendered by
   Cycles through one of its cameras in both splat styles, each under the colour
   settings it needs, against the backend rasterizer (PSNR).

Run:  .venv/bin/python benchmarks/bench_native_splats.py [--blender 5.3.0] [--count 1000000]
(needs .venv-blender/5.3.0 from tools/setup_blender.sh). Writes
benchmarks/results/native_splats.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
SIZE = (160, 120)


def blender_side(work: Path, count: int) -> None:
    """Runs in the Blender 5.3 Python: timings and Cycles renders, written to work/blender.json."""
    import types

    sys.path.insert(0, str(REPO / "backend"))
    package = types.ModuleType("yonosplat_addon")
    package.__path__ = [str(REPO / "yonosplat_addon")]
    sys.modules.setdefault("yonosplat_addon", package)
    import bpy
    from mathutils import Matrix

    from yonosplat.io.ply import read_ply
    from yonosplat_addon import camera_convert
    from yonosplat_addon.scene_builder import apply_camera_settings
    from yonosplat_addon.splats import apply_splat_render_settings, build_splats

    def clear():
        bpy.ops.wm.read_factory_settings(use_empty=True)

    results = {"blender": bpy.app.version_string, "count": count, "ours_s": [], "blender_s": []}
    big = work / "big.ply"
    for _ in range(3):
        clear()
        start = time.perf_counter()
        cloud = read_ply(big)
        build_splats("ours", bpy.context.scene.collection, cloud, style="NATIVE")
        results["ours_s"].append(time.perf_counter() - start)
        del cloud
        clear()
        start = time.perf_counter()
        bpy.ops.wm.ply_import(filepath=str(big))
        results["blender_s"].append(time.perf_counter() - start)

    frame = json.loads((work / "camera.json").read_text())
    renders = {}
    for label, style, native, samples in (("geometry_nodes_raw", "GEOMETRY_NODES", False, 1),
                                          ("native_standard", "NATIVE", True, 32),
                                          ("native_raw", "NATIVE", False, 32)):
        clear()
        scene = bpy.context.scene
        cloud = read_ply(work / "demo.ply")
        build_splats("splats", scene.collection, cloud, style=style, preview_density=1.0)
        data = bpy.data.cameras.new("camera")
        apply_camera_settings(data, camera_convert.intrinsics_to_blender(np.array(frame["K"]), *SIZE))
        camera = bpy.data.objects.new("camera", data)
        camera.matrix_world = Matrix(camera_convert.opencv_c2w_to_blender_matrix(np.array(frame["c2w"])).tolist())
        scene.collection.objects.link(camera)
        scene.camera = camera
        scene.render.engine = "CYCLES"
        scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = *SIZE, 100
        apply_splat_render_settings(scene, samples=samples, native=native)
        scene.render.filepath = str(work / f"{label}.png")
        start = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        renders[label] = {"seconds": time.perf_counter() - start, "samples": samples,
                          "view_transform": scene.view_settings.view_transform}
    results["renders"] = renders
    (work / "blender.json").write_text(json.dumps(results))


def _demo_reconstruction(work: Path) -> tuple[Path, dict]:
    """The demo's reconstruction (reconstructed here if out/demo has none) and its first camera at SIZE."""
    folder = REPO / "out" / "demo"
    if not (folder / "gaussians.ply").is_file():
        folder = work / "demo"
        subprocess.run([str(REPO / ".venv" / "bin" / "yonosplat"), "reconstruct",
                        str(REPO / "backend" / "yonosplat" / "assets" / "samples" / "scene"), "--out", str(folder)],
                       check=True)
    from yonosplat.io.cameras import read_transforms

    view = read_transforms(folder / "transforms.json")[0]
    K = np.asarray(view.K, dtype=np.float64).copy()
    K[0] *= SIZE[0] / view.width
    K[1] *= SIZE[1] / view.height
    return folder / "gaussians.ply", {"c2w": np.asarray(view.c2w).tolist(), "K": K.tolist()}


def _reference(ply: Path, frame: dict) -> np.ndarray:
    import torch

    from yonosplat.io.ply import read_ply
    from yonosplat.render import rasterize
    from yonosplat.core.sh import evaluate_sh

    cloud = read_ply(ply)
    t = {k: torch.as_tensor(np.asarray(getattr(cloud, k)), dtype=torch.float32)
         for k in ("means", "rotations", "scales", "opacities", "sh")}
    c2w = np.asarray(frame["c2w"])
    directions = t["means"] - torch.as_tensor(c2w[:3, 3], dtype=torch.float32)
    colours = evaluate_sh(t["sh"], directions / directions.norm(dim=1, keepdim=True), cloud.sh_degree)
    image, _, _ = rasterize(t["means"], t["rotations"], t["scales"], t["opacities"], colours,
                            torch.as_tensor(np.linalg.inv(c2w)[None], dtype=torch.float32),
                            torch.as_tensor(np.asarray(frame["K"])[None], dtype=torch.float32), *SIZE)
    return np.round(np.clip(image[0].numpy(), 0, 1) * 255) / 255


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--blender", default="5.3.0")
    parser.add_argument("--count", type=int, default=1_000_000)
    args = parser.parse_args()
    python = REPO / ".venv-blender" / args.blender / "bin" / "python"
    if not python.is_file():
        sys.exit(f"no Blender {args.blender} environment: run 'bash tools/setup_blender.sh {args.blender}'")
    sys.path.insert(0, str(REPO / "backend"))
    from PIL import Image

    from yonosplat.io.ply import write_ply

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        rng = np.random.default_rng(0)
        n = args.count
        q = rng.normal(size=(n, 4)).astype(np.float32)
        write_ply(work / "big.ply", means=rng.uniform(-2, 2, (n, 3)).astype(np.float32),
                  scales=rng.uniform(0.002, 0.02, (n, 3)).astype(np.float32),
                  rotations=q / np.linalg.norm(q, axis=1, keepdims=True), opacities=rng.uniform(0.05, 0.95, n),
                  sh=(rng.normal(size=(n, 16, 3)) * 0.3).astype(np.float32))
        demo_ply, frame = _demo_reconstruction(work)
        (work / "demo.ply").write_bytes(demo_ply.read_bytes())
        (work / "camera.json").write_text(json.dumps(frame))
        subprocess.run([str(python), __file__, "--blender-side", str(work), str(n)], check=True,
                       env=dict(os.environ, BLENDER_USER_RESOURCES=str(work / "user")))
        blender = json.loads((work / "blender.json").read_text())
        reference = _reference(work / "demo.ply", frame)
        for label, record in blender["renders"].items():
            image = np.asarray(Image.open(work / f"{label}.png").convert("RGB"), dtype=np.float64) / 255
            record["psnr_db_vs_rasterizer"] = float(10 * np.log10(1 / np.mean((image - reference) ** 2)))
        from yonosplat.io.ply import read_ply

        blender["demo_gaussians"] = len(read_ply(work / "demo.ply").means)
    blender["load_average"] = os.getloadavg()
    ours, theirs = float(np.median(blender["ours_s"])), float(np.median(blender["blender_s"]))
    blender["ratio"] = ours / theirs
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "native_splats.json").write_text(json.dumps(blender, indent=1))
    rows = [f"# Native Gaussian splats (Blender {blender['blender']})", "",
            f"Load average at the end: {blender['load_average'][0]:.2f}. Written by `benchmarks/bench_native_splats.py`.", "",
            f"## Build: {n:,} splats, SH degree 3, median of 3 (alternating)", "",
            "| Path | Seconds |", "|---|---|",
            f"| Import PLY, style Native (read_ply + build_native_splat_object) | {ours:.2f} |",
            f"| Blender's own `wm.ply_import` | {theirs:.2f} |",
            f"| Ratio (target: at most 2) | {ours / theirs:.2f} |", "",
            f"## Look: the demo's reconstruction ({blender['demo_gaussians']:,} Gaussians), its first camera, "
            f"{SIZE[0]}x{SIZE[1]}, Cycles CPU, against the backend rasterizer", "",
            "| Style | View transform | Samples | PSNR (dB) | Render (s) |", "|---|---|---|---|---|"]
    for label, record in blender["renders"].items():
        rows.append(f"| {label.split('_')[0].replace('geometry', 'Geometry Nodes').replace('native', 'Native')} | "
                    f"{record['view_transform']} | {record['samples']} | {record['psnr_db_vs_rasterizer']:.1f} | "
                    f"{record['seconds']:.1f} |")
    (RESULTS / "native_splats.md").write_text("\n".join(rows) + "\n")
    print("\n".join(rows))


if __name__ == "__main__":
    if "--blender-side" in sys.argv:
        i = sys.argv.index("--blender-side")
        blender_side(Path(sys.argv[i + 1]), int(sys.argv[i + 2]))
    else:
        main()
