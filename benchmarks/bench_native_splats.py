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
from splat_scene import demo_reconstruction, import_addon_package, place_camera, psnr_against, rasterized

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
SIZE = (160, 120)


def blender_side(work: Path, count: int) -> None:
    """Runs in the Blender 5.3 Python: timings and Cycles renders, written to work/blender.json."""
    import_addon_package()
    import bpy

    from yonosplat.io.ply import read_ply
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
        place_camera(scene, frame)
        scene.render.engine = "CYCLES"
        apply_splat_render_settings(scene, samples=samples, native=native)
        scene.render.filepath = str(work / f"{label}.png")
        start = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        renders[label] = {"seconds": time.perf_counter() - start, "samples": samples,
                          "view_transform": scene.view_settings.view_transform}
    results["renders"] = renders
    (work / "blender.json").write_text(json.dumps(results))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--blender", default="5.3.0")
    parser.add_argument("--count", type=int, default=1_000_000)
    args = parser.parse_args()
    python = REPO / ".venv-blender" / args.blender / "bin" / "python"
    if not python.is_file():
        sys.exit(f"no Blender {args.blender} environment: run 'bash tools/setup_blender.sh {args.blender}'")
    sys.path.insert(0, str(REPO / "backend"))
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
        demo_ply, frame = demo_reconstruction(work, SIZE)
        (work / "demo.ply").write_bytes(demo_ply.read_bytes())
        (work / "camera.json").write_text(json.dumps(frame))
        subprocess.run([str(python), __file__, "--blender-side", str(work), str(n)], check=True,
                       env=dict(os.environ, BLENDER_USER_RESOURCES=str(work / "user")))
        blender = json.loads((work / "blender.json").read_text())
        reference = rasterized(work / "demo.ply", frame)
        for label, record in blender["renders"].items():
            record["psnr_db_vs_rasterizer"] = psnr_against(work / f"{label}.png", reference)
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
