"""Benchmark the add-on around the splat object: install, reconstruct, import/export, demo.

Measures, in bpy (module mode) on this machine:
- installing the extension zip and registering it (and that torch is not imported);
- yonosplat.reconstruct on the bundled sample scene, split into the backend
  (runner.run_reconstruction: reading images + network) and building the Blender data
  (scene_builder.build_result: cameras + splat object), and the operator end to end;
- yonosplat.export_ply and yonosplat.import_ply on that result, beside Blender's own
  PLY importer (bpy.ops.wm.ply_import) on the same file;
- fidelity through the add-on's own cameras: 300 random Gaussians put into Blender by
  scene_builder.build_result (a non-square image, off-centre principal point, Z-up),
  rendered by Cycles from the camera it made, against the backend's rasterizer (PSNR);
- the demo: Cycles render of the reconstructed sample scene from the first input camera
  against the backend's rasterizer from the same camera (PSNR).

Run:  .venv/bin/python benchmarks/bench_addon_core.py [--preset tiny | --checkpoint PATH] [--samples 64]
Writes benchmarks/results/addon_core.json and addon_core.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"


def timed(fn):
    start = time.perf_counter()
    value = fn()
    return value, time.perf_counter() - start


def controlled_fidelity(bpy, runner, scene_builder, package, samples: int) -> dict:
    """Known Gaussians through build_result's camera: Cycles vs the backend rasterizer."""
    from importlib import import_module

    import numpy as np
    import torch
    from PIL import Image
    from yonosplat.core import Cameras, GaussianScene
    from yonosplat.reconstruction import Reconstruction
    from yonosplat.render import rasterize

    apply_splat_render_settings = import_module(package + ".splats").apply_splat_render_settings
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    rng = np.random.default_rng(0)
    count, width, height = 300, 64, 48
    K = np.array([[70.0, 0, 29.3], [0, 70.0, 26.1], [0, 0, 1]], np.float32)
    c2w = np.eye(4, dtype=np.float32)
    c2w[:3, 3] = [0.1, -0.05, -0.2]
    means = (rng.uniform(-1, 1, (count, 3)) * [1.0, 0.7, 0.5] + [0, 0, 3]).astype(np.float32)
    quats = rng.normal(size=(count, 4))
    quats = (quats / np.linalg.norm(quats, axis=1, keepdims=True)).astype(np.float32)
    scales = rng.uniform(0.03, 0.15, (count, 3)).astype(np.float32)
    opacities = rng.uniform(0.3, 1.0, count).astype(np.float32)
    sh = (rng.normal(size=(count, 1, 3)) * 0.8).astype(np.float32)
    recon = Reconstruction(
        scene=GaussianScene(means, scales, quats, opacities, sh),
        cameras=Cameras.of_size(c2w[None], K[None], width, height), view_index=np.zeros(count, np.int32),
        predicted_focal=K[None, [0, 1], [0, 1]], model_intrinsics=K[None], model_size=(width, height))
    outcome = runner.ReconstructionOutcome(recon, ["probe.png"], [None], [])
    collection = scene_builder.build_result(scene, outcome, "fidelity", z_up=True, preview_density=1.0)
    scene.camera = next(o for o in collection.objects if o.type == "CAMERA")
    apply_splat_render_settings(scene, samples=samples)
    scene.render.engine, scene.cycles.device = "CYCLES", "CPU"
    scene.render.image_settings.file_format = "PNG"
    path = Path(tempfile.mkdtemp()) / "cycles.png"
    scene.render.filepath = str(path)
    _, seconds = timed(lambda: bpy.ops.render.render(write_still=True))
    w2c = torch.from_numpy(np.linalg.inv(c2w.astype(np.float64))[None]).float()
    with torch.no_grad():
        colors, _, _ = rasterize(torch.from_numpy(means), torch.from_numpy(quats), torch.from_numpy(scales),
                                 torch.from_numpy(opacities), torch.from_numpy(sh), w2c, torch.from_numpy(K[None]),
                                 width, height, sh_degree=0, backgrounds=torch.zeros(1, 3))
    reference = np.round(colors[0].clamp(0, 1).numpy() * 255) / 255
    cycles = np.asarray(Image.open(path).convert("RGB"), dtype=np.float64) / 255
    psnr = 10 * np.log10(1.0 / np.mean((cycles - reference) ** 2))
    return {"gaussians": count, "size": [width, height], "cycles_samples": samples,
            "render_s": round(seconds, 2), "psnr_db": round(float(psnr), 2)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny", help="model preset (default tiny: an untrained network)")
    parser.add_argument("--checkpoint", default=None, help="a checkpoint instead of the preset")
    parser.add_argument("--samples", type=int, default=64, help="Cycles samples for the demo render")
    parser.add_argument("--render-width", type=int, default=96)
    args = parser.parse_args()
    preset = None if args.checkpoint else args.preset

    scratch = Path(tempfile.mkdtemp(prefix="yonosplat-bench-"))
    os.environ["BLENDER_USER_RESOURCES"] = str(scratch / "user")  # before bpy starts
    sys.path.insert(0, str(ROOT / "tools"))
    import build_extension

    zip_path = build_extension.build(scratch / "yonosplat.zip")
    import bpy

    figures: dict = {}
    _, figures["install_and_register_s"] = timed(lambda: bpy.ops.extensions.package_install_files(
        filepath=str(zip_path), repo="user_default", enable_on_install=True))
    figures["torch_imported_by_registration"] = "torch" in sys.modules

    package = sys.modules["bl_ext.user_default.yonosplat.yonosplat_addon"].__name__
    from importlib import import_module

    runner = import_module(package + ".runner")
    scene_builder = import_module(package + ".scene_builder")
    camera_files = import_module(package + ".camera_files")
    samples = ROOT / "backend" / "yonosplat" / "assets" / "samples" / "scene"
    known = camera_files.read_known_cameras(str(samples / "transforms.json"))
    request = runner.ReconstructionRequest(inputs=[str(samples)], known_cameras=known, use_known_intrinsics=True,
                                           preset=preset, checkpoint=args.checkpoint, device="cpu")
    _, figures["model_load_s"] = timed(lambda: runner.load_model_cached(args.checkpoint, preset, "cpu"))
    outcome, figures["backend_run_s"] = timed(lambda: runner.run_reconstruction(request))
    recon = outcome.reconstruction
    figures["gaussians"], figures["views"] = recon.num_gaussians, recon.num_views
    collection, figures["build_blender_data_s"] = timed(
        lambda: scene_builder.build_result(bpy.context.scene, outcome, "bench", z_up=True))

    # The operator as a script calls it, with the cameras just made as known intrinsics
    # (an untrained network may predict a zero focal length on its own).
    for obj in bpy.context.view_layer.objects:
        obj.select_set(obj.type == "CAMERA" and obj.name in collection.objects)
    _, figures["operator_end_to_end_s"] = timed(lambda: bpy.ops.yonosplat.reconstruct(
        directory=str(samples), model_preset=preset or "", checkpoint=args.checkpoint or "", device="cpu",
        views=2, use_scene_intrinsics=True))
    figures["operator_views"] = 2

    splat = next(o for o in collection.objects if o.type == "MESH")
    for other in bpy.context.view_layer.objects:
        other.select_set(False)
    splat.select_set(True)
    bpy.context.view_layer.objects.active = splat
    ply = scratch / "bench.ply"
    try:
        _, figures["export_ply_s"] = timed(lambda: bpy.ops.yonosplat.export_ply(filepath=str(ply)))
        _, figures["import_ply_s"] = timed(lambda: bpy.ops.yonosplat.import_ply(filepath=str(ply)))
        _, figures["blender_ply_import_s"] = timed(lambda: bpy.ops.wm.ply_import(filepath=str(ply)))
        figures["ply_mib"] = round(ply.stat().st_size / 2**20, 2)
    except Exception as exc:  # the PLY module may not be there yet
        figures["ply_error"] = str(exc)

    figures["fidelity_controlled"] = controlled_fidelity(bpy, runner, scene_builder, package, args.samples)

    demo = import_module(package + ".demo")
    summary, figures["demo_s"] = timed(lambda: demo.write_demo(
        scratch / "demo", checkpoint=args.checkpoint, preset=preset, device="cpu",
        render_width=args.render_width, samples=args.samples))
    figures["demo"] = {k: summary[k] for k in ("gaussians", "views", "render_size", "cycles_samples",
                                               "psnr_cycles_vs_rasterizer") if k in summary}
    figures["peak_rss_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)

    meta = {"machine": f"{platform.machine()}, {os.cpu_count()} CPUs", "bpy": bpy.app.version_string,
            "python": platform.python_version(), "model": args.checkpoint or f"preset {preset} (untrained)",
            "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "load_average_1min": round(os.getloadavg()[0], 1)}  # shared machine: timings scale with load
    RESULTS.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(ROOT / "backend"))
    from yonosplat.io.atomic import atomic_write

    with atomic_write(RESULTS / "addon_core.json", "w") as handle:
        json.dump({"meta": meta, "figures": figures}, handle, indent=2, default=str)
    rows = [(k, v) for k, v in figures.items() if k != "demo"]
    lines = [f"# Add-on core benchmark", "", f"{meta['machine']}, bpy {meta['bpy']}, Python {meta['python']}, "
             f"model: {meta['model']}, {meta['when']}, load average {meta['load_average_1min']} "
             "(the 2 cores are shared: wall times grow with the load).", "", "| figure | value |", "|---|---:|"]
    lines += [f"| {k} | {round(v, 3) if isinstance(v, float) else v} |" for k, v in rows]
    lines += ["", f"Demo (Cycles vs the backend's rasterizer, same camera): {json.dumps(figures['demo'])}", ""]
    with atomic_write(RESULTS / "addon_core.md", "w") as handle:
        handle.write("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
