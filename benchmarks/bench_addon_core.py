"""Benchmark the add-on around the splat object: install, reconstruct, import/export, demo.

Measures, in bpy (module mode) on this machine:
- installing the extension zip and registering it (and that torch is not imported);
- yonosplat.reconstruct on the bundled sample scene, split into the backend
  (runner.run: reading images + network) and building the Blender data
  (scene_builder.build_result: cameras + splat object), and the operator end to end;
- yonosplat.export_ply and yonosplat.import_ply on that result, beside Blender's own
  PLY importer (bpy.ops.wm.ply_import) on the same file;
- the demo: Cycles render of the splat object from the first input camera against the
  backend's rasterizer from the same camera (PSNR).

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
    outcome, figures["backend_run_s"] = timed(lambda: runner.run(request))
    recon = outcome.reconstruction
    figures["gaussians"], figures["views"] = recon.num_gaussians, recon.num_views
    collection, figures["build_blender_data_s"] = timed(
        lambda: scene_builder.build_result(bpy.context.scene, outcome, "bench", z_up=True))

    settings = bpy.context.scene.yonosplat
    settings.use_scene_intrinsics = False
    _, figures["operator_end_to_end_s"] = timed(lambda: bpy.ops.yonosplat.reconstruct(
        directory=str(samples), model_preset=preset or "", checkpoint=args.checkpoint or "", device="cpu",
        views=2))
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

    demo = import_module(package + ".demo")
    summary, figures["demo_s"] = timed(lambda: demo.write_demo(
        scratch / "demo", checkpoint=args.checkpoint, preset=preset, device="cpu",
        render_width=args.render_width, samples=args.samples))
    figures["demo"] = {k: summary[k] for k in ("gaussians", "views", "render_size", "cycles_samples",
                                               "psnr_cycles_vs_rasterizer") if k in summary}
    figures["peak_rss_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)

    meta = {"machine": f"{platform.machine()}, {os.cpu_count()} CPUs", "bpy": bpy.app.version_string,
            "python": platform.python_version(), "model": args.checkpoint or f"preset {preset} (untrained)",
            "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    RESULTS.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(ROOT / "backend"))
    from yonosplat.io.atomic import atomic_write

    with atomic_write(RESULTS / "addon_core.json", "w") as handle:
        json.dump({"meta": meta, "figures": figures}, handle, indent=2, default=str)
    rows = [(k, v) for k, v in figures.items() if k != "demo"]
    lines = [f"# Add-on core benchmark", "", f"{meta['machine']}, bpy {meta['bpy']}, Python {meta['python']}, "
             f"model: {meta['model']}, {meta['when']}.", "", "| figure | value |", "|---|---:|"]
    lines += [f"| {k} | {round(v, 3) if isinstance(v, float) else v} |" for k, v in rows]
    lines += ["", f"Demo (Cycles vs the backend's rasterizer, same camera): {json.dumps(figures['demo'])}", ""]
    with atomic_write(RESULTS / "addon_core.md", "w") as handle:
        handle.write("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
