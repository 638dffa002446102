"""Benchmark the splat object in Blender (bpy module) with a million Gaussians.

Measures, on this machine:
- build: build_splat_object (mesh, attributes, modifier, material);
- export: splat_object_to_scene (identity, and with a rotated/scaled object), and
  writing the 3DGS PLY file (yonosplat.io.ply when present, else a numpy writer here);
- preview: depsgraph evaluation of the splat modifier at the default preview density
  (the Python depsgraph is the viewport one, so Is Viewport is true), first and repeated,
  and at full density (what a render evaluates);
- Blender's own PLY importer (bpy.ops.wm.ply_import) on the same PLY file;
- fidelity: a Cycles render of 300 splats against a brute-force 3DGS reference (PSNR).

Run:  .venv/bin/python benchmarks/bench_addon.py [--count 1000000] [--render-count 200000]
Writes benchmarks/results/addon.json and addon.md (and addon.fidelity.png).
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
import types
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
sys.path[:0] = [str(REPO / "backend"), str(REPO / "tests")]
# Import the splat package without the add-on's registration module (not measured here).
_package = types.ModuleType("yonosplat_addon")
_package.__path__ = [str(REPO / "yonosplat_addon")]
sys.modules.setdefault("yonosplat_addon", _package)

import bpy  # noqa: E402
import mathutils  # noqa: E402

from yonosplat.io.atomic import atomic_write  # noqa: E402
from yonosplat.core import GaussianScene  # noqa: E402
from yonosplat_addon.splats import build_splat_object, splat_object_to_scene  # noqa: E402
from yonosplat_addon.splats.inputs import get_input, set_input  # noqa: E402


def timed(function, *args, **kwargs):
    start = time.perf_counter()
    value = function(*args, **kwargs)
    return value, time.perf_counter() - start


def random_gaussians(count: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    quats = rng.normal(size=(count, 4)).astype(np.float32)
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    return {
        "means": rng.uniform(-2, 2, (count, 3)).astype(np.float32),
        "scales": rng.uniform(0.002, 0.02, (count, 3)).astype(np.float32),
        "rotations": quats,
        "opacities": rng.uniform(0.05, 1.0, count).astype(np.float32),
        "sh": rng.normal(size=(count, 1, 3)).astype(np.float32),
    }


REPEATS = 3


def write_ply(path: Path, scene) -> str:
    from yonosplat.io.ply import write_ply as project_writer

    project_writer(path, scene)
    return "yonosplat.io.ply.write_ply"


def median(values) -> float:
    return float(np.median(values))


def reevaluate(obj) -> int:
    obj.update_tag()
    return evaluate(obj)


def evaluate(obj) -> int:
    depsgraph = bpy.context.evaluated_depsgraph_get()
    geometry = obj.evaluated_get(depsgraph).evaluated_geometry()
    instances = geometry.instances_pointcloud()
    return len(instances.points) if instances is not None else 0


def add_camera(scene):
    camera = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
    matrix = np.eye(4)
    matrix[:3, 3] = (0.0, 0.0, 8.0)
    camera.matrix_world = mathutils.Matrix(matrix.tolist())
    scene.collection.objects.link(camera)
    scene.camera = camera
    return camera


def bench_million(count: int, folder: Path) -> dict:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    add_camera(scene)
    data = GaussianScene(**random_gaussians(count))
    results = {"count": count}

    # The first build in a file also creates the node groups and the material.
    first, results["build_first_s"] = timed(build_splat_object, "bench", scene.collection, data)
    repeats = []
    for _ in range(REPEATS):
        obj, seconds = timed(build_splat_object, "bench", scene.collection, data)
        repeats.append(seconds)
        bpy.data.objects.remove(obj)
    results["build_s"] = median(repeats)
    obj = first
    modifier = obj.modifiers[0]
    results["preview_density"] = get_input(modifier, "Preview Density")

    shown, results["preview_first_eval_s"] = timed(evaluate, obj)
    results["preview_instances"] = shown
    results["preview_repeat_eval_s"] = median([timed(reevaluate, obj)[1] for _ in range(REPEATS)])
    set_input(modifier, "Preview Density", 1.0)
    results["full_instances"], results["full_eval_s"] = timed(reevaluate, obj)
    set_input(modifier, "Preview Density", 0.2)
    reevaluate(obj)

    arrays, results["export_arrays_s"] = timed(splat_object_to_scene, obj)
    results["export_arrays_s"] = median([timed(splat_object_to_scene, obj)[1] for _ in range(REPEATS)])
    obj.matrix_world = mathutils.Matrix.Rotation(0.5, 4, "Z") @ mathutils.Matrix.Scale(1.3, 4)
    _, results["export_arrays_similarity_s"] = timed(splat_object_to_scene, obj)
    obj.matrix_world = mathutils.Matrix.Diagonal((1.0, 2.0, 0.5, 1.0))
    _, results["export_arrays_nonuniform_s"] = timed(splat_object_to_scene, obj)
    ply_path = folder / "bench.ply"
    results["ply_writer"], results["export_ply_write_s"] = timed(write_ply, ply_path, arrays)
    results["export_ply_write_s"] = median([timed(write_ply, ply_path, arrays)[1] for _ in range(REPEATS)])
    results["export_total_s"] = results["export_arrays_s"] + results["export_ply_write_s"]
    results["ply_bytes"] = ply_path.stat().st_size

    bpy.ops.wm.read_factory_settings(use_empty=True)
    imports = []
    for _ in range(REPEATS):
        _, seconds = timed(bpy.ops.wm.ply_import, filepath=str(ply_path))
        imports.append(seconds)
    results["blender_ply_import_s"] = median(imports)
    imported = bpy.context.selected_objects[0]
    results["blender_ply_import_vertices"] = len(imported.data.vertices)
    results["blender_ply_import_attributes"] = sorted(a.name for a in imported.data.attributes
                                                      if not a.name.startswith("."))
    try:
        from yonosplat.io.ply import read_ply
    except ImportError:
        read_ply = None
    if read_ply is not None:  # the same file through the project's reader into a splat object
        def import_as_splats():
            cloud = read_ply(ply_path)
            return build_splat_object("imported", bpy.context.scene.collection, cloud)
        results["splat_import_s"] = median([timed(import_as_splats)[1] for _ in range(REPEATS)])
    results["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return results


def bench_fidelity(folder: Path) -> dict:
    """Cycles against a brute-force 3DGS reference and the backend rasterizer, at the default
    settings (1 sample, pixel centres) and anti-aliased (64 samples)."""
    import test_splats as reference  # the test's scene and brute-force 3DGS renderer

    results = {"gaussians": 300, "width": reference.WIDTH, "height": reference.HEIGHT, "sh_degree": 3, "runs": []}
    for samples in (1, 64):
        out = folder / f"fidelity_{samples}"
        out.mkdir()
        _, seconds = timed(reference.scenario_fidelity, out, samples)
        means, covs, scene, colours, w2c, K, directions = reference._fidelity_reference(out)
        expected = reference.reference_render(means, covs, scene["opacities"], colours, w2c, K,
                                              reference.WIDTH, reference.HEIGHT)
        rendered = reference._read_png(out / "cycles.png")
        results["runs"].append({"samples": samples, "build_and_render_s": seconds,
                                "psnr_db_vs_bruteforce": reference.psnr(rendered, expected),
                                "psnr_db_vs_backend_rasterize": _backend_psnr(reference, rendered, means, scene,
                                                                              w2c, K, directions)})
        if samples == 1:
            from PIL import Image

            side_by_side = np.clip(np.concatenate([rendered, expected], axis=1), 0, 1)
            with atomic_write(RESULTS / "addon.fidelity.png", "wb") as handle:
                Image.fromarray((side_by_side * 255 + 0.5).astype(np.uint8)).save(handle, format="PNG")
    return results


def _backend_psnr(reference, rendered, means, scene, w2c, K, directions):
    """The backend's rasterizer (torch) from the same camera, SH evaluated by the backend."""
    try:
        import torch
        from scipy.spatial.transform import Rotation

        from yonosplat.render import rasterize
        from yonosplat.core.sh import evaluate_sh
    except ImportError as missing:
        print(f"backend rasterizer comparison skipped: {missing}")
        return None

    def tensor(array):
        return torch.as_tensor(np.asarray(array), dtype=torch.float32)

    turn = Rotation.from_matrix(scene["placement"][:3, :3]).as_quat()[[3, 0, 1, 2]]
    quats = reference._quat_multiply(turn[None], scene["rotations"].astype(np.float64))
    image, _, _ = rasterize(tensor(means), tensor(quats), tensor(scene["scales"]), tensor(scene["opacities"]),
                            evaluate_sh(tensor(scene["sh"]), tensor(directions), 3), tensor(w2c[None]),
                            tensor(K[None]), reference.WIDTH, reference.HEIGHT)
    return reference.psnr(rendered, image[0].numpy().astype(np.float64))


def bench_render(count: int, folder: Path, width: int = 128, height: int = 96, samples: int = 1) -> dict:
    """A Cycles render of many random splats (opt-in: slow on two cores)."""
    from yonosplat_addon.splats import apply_splat_render_settings

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    add_camera(scene)
    build_splat_object("render", scene.collection, GaussianScene(**random_gaussians(count)))
    scene.render.engine = "CYCLES"
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = width, height, 100
    apply_splat_render_settings(scene, samples=samples)
    scene.render.filepath = str(folder / "render.png")
    _, seconds = timed(bpy.ops.render.render, write_still=True)
    return {"count": count, "width": width, "height": height, "samples": samples, "render_s": seconds}


def markdown(results: dict) -> str:
    m, f = results["million"], results["fidelity"]
    rows = [
        ("Build object + modifier, first in the file (also creates node groups + material)",
         m["build_first_s"], "< 1.5 s"),
        ("Build object + modifier, later builds (median of 3)", m["build_s"], "< 1.5 s"),
        (f"Preview eval, density {m['preview_density']:.2f}, first ({m['preview_instances']} instances)",
         m["preview_first_eval_s"], "< 1 s"),
        ("Preview eval, repeated (median of 3)", m["preview_repeat_eval_s"], "< 1 s"),
        (f"Full eval, density 1 ({m['full_instances']} instances)", m["full_eval_s"], ""),
        ("Export arrays, identity matrix (median of 3)", m["export_arrays_s"], ""),
        ("Export arrays, rotation + uniform scale", m["export_arrays_similarity_s"], ""),
        ("Export arrays, non-uniform scale (covariance re-decomposed)", m["export_arrays_nonuniform_s"], ""),
        (f"Write PLY, median of 3 ({m['ply_writer']})", m["export_ply_write_s"], ""),
        ("Export total (arrays + PLY)", m["export_total_s"], "< 1.5 s"),
        ("Blender's own PLY import (bpy.ops.wm.ply_import), same file, median of 3", m["blender_ply_import_s"], ""),
    ]
    if "splat_import_s" in m:
        rows.append(("Same file as a splat object (yonosplat.io.ply.read_ply + build_splat_object), median of 3",
                     m["splat_import_s"], ""))
    lines = [f"# Splat object benchmark ({m['count']:,} Gaussians)", "",
             f"Machine: {results['machine']}. Run: `{results['command']}` at {results['when']}; "
             f"load average before/after: {results['load_before']} / {results['load_after']} "
             "(a shared machine: other work inflates these times).", "",
             "| step | seconds | target |", "|---|---:|---|"]
    lines += [f"| {name} | {seconds:.3f} | {target} |" for name, seconds, target in rows]
    lines += ["", f"Blender's importer made a point mesh of {m['blender_ply_import_vertices']:,} vertices "
              f"with raw attributes ({', '.join(m['blender_ply_import_attributes'])}): no splat shading.",
              f"PLY size {m['ply_bytes'] / 2**20:.1f} MiB; peak RSS {m['peak_rss_mib']:.0f} MiB.", "",
              f"Fidelity: Cycles renders of {f['gaussians']} splats (SH degree {f['sh_degree']}) at "
              f"{f['width']}x{f['height']} with `apply_splat_render_settings` (side by side, 1 sample: "
              "addon.fidelity.png, left Cycles, right brute-force reference):", "",
              "| Cycles samples | PSNR vs brute-force 3DGS | PSNR vs yonosplat.render.rasterize | build + render s |",
              "|---:|---:|---:|---:|"]
    for run in f["runs"]:
        backend = run["psnr_db_vs_backend_rasterize"]
        lines.append(f"| {run['samples']} | {run['psnr_db_vs_bruteforce']:.2f} dB | "
                     + (f"{backend:.2f} dB" if backend is not None else "n/a") + f" | {run['build_and_render_s']:.1f} |")
    lines += ["", "One sample lands on each pixel centre, like a rasterizer; 64 samples average the pixel area "
              "(anti-aliased), which differs from point samples where splats are smaller than a pixel.", ""]
    if results.get("render"):
        r = results["render"]
        lines += [f"Cycles render of {r['count']:,} random splats at {r['width']}x{r['height']}, {r['samples']} "
                  f"samples (CPU): {r['render_s']:.1f} s.", ""]
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=1_000_000, help="number of Gaussians")
    parser.add_argument("--render-count", type=int, default=0,
                        help="also time a Cycles render of this many splats (0: skip; slow on two cores)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        results = {
            "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
                       f"bpy {bpy.app.version_string}, Python {platform.python_version()}",
            "command": f"python benchmarks/bench_addon.py --count {args.count} --render-count {args.render_count}",
            "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "load_before": [round(x, 2) for x in os.getloadavg()],
            "million": bench_million(args.count, Path(scratch)),
            "fidelity": bench_fidelity(Path(scratch)),
            "render": bench_render(args.render_count, Path(scratch)) if args.render_count else None,
        }
        results["load_after"] = [round(x, 2) for x in os.getloadavg()]
    RESULTS.mkdir(parents=True, exist_ok=True)
    with atomic_write(RESULTS / "addon.json", "w") as handle:
        json.dump(results, handle, indent=2)
    with atomic_write(RESULTS / "addon.md", "w") as handle:
        handle.write(markdown(results))
    print(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
