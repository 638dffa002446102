"""The splat object as users render it: Cycles and EEVEE, both splat styles, and the redo.

On the demo's reconstruction (the six sample photos, default model) through its first
camera, against the backend rasterizer (PSNR), under apply_splat_render_settings:

1. Cycles, 320x240, 4 samples: the Geometry Nodes object and Blender 5.3's Native one,
   alternating, ROUNDS rounds each, in one Blender process.
2. Cycles, Geometry Nodes object, 160x120, 1 sample: time and PSNR against the number of
   transparent bounces (the setting that trades one for the other).
3. EEVEE, 64x48: each style at the samples it needs, each in a fresh Blender process (the
   first EEVEE render of a process compiles its shaders; that time is given apart).
   A run that does not finish within --eevee-timeout is reported as such.
4. Reconstruct in bpy 5.0.1 (the add-on registered, the backend in process): the first
   run, then the same call with another preview density, then with the panel's again: each
   finds the kept result (redo_cache.py) and rebuilds the scene from it, which is what a redo
   does (bpy without a window has no redo panel to drive).

Run:  .venv/bin/python benchmarks/bench_splat_render.py [--blender 5.3.0] [--rounds 2]
(needs .venv-blender/5.3.0 from tools/setup_blender.sh). Writes
benchmarks/results/splat_render.{json,md}.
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
from splat_scene import demo_reconstruction, first_camera, import_addon_package, place_camera, psnr_against, rasterized

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
CYCLES_SIZE, BOUNCES_SIZE, EEVEE_SIZE = (320, 240), (160, 120), (64, 48)
BOUNCES = (64, 128, 256, 1024)
EEVEE_SAMPLES = {"GEOMETRY_NODES": (1,), "NATIVE": (16,)}


# ---------------------------------------------------------------------- Blender side

def _scene_with(ply: Path, frame: dict, style: str):
    import bpy

    from yonosplat.io.ply import read_ply
    from yonosplat_addon.splats import build_splats

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    build_splats("splats", scene.collection, read_ply(ply), style=style, preview_density=1.0)
    place_camera(scene, frame)
    return scene


def _render(scene, png: Path) -> float:
    import bpy

    scene.render.filepath = str(png)
    start = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    return time.perf_counter() - start


def cycles_side(work: Path, rounds: int) -> None:
    """Parts 1 and 2, in Blender 5.3's Python; writes work/cycles.json."""
    import_addon_package()
    import bpy

    from yonosplat_addon.splats import apply_splat_render_settings

    frame = json.loads((work / "camera_320.json").read_text())
    results = {"blender": bpy.app.version_string, "styles": {"GEOMETRY_NODES": [], "NATIVE": []}}
    for _ in range(rounds):
        for style in ("GEOMETRY_NODES", "NATIVE"):
            scene = _scene_with(work / "demo.ply", frame, style)
            apply_splat_render_settings(scene, samples=4, native=style == "NATIVE", engine="CYCLES")
            scene.cycles.device = "CPU"
            results["styles"][style].append(_render(scene, work / f"cycles_{style}.png"))
            results.setdefault("transparent_bounces", scene.cycles.transparent_max_bounces)
    frame = json.loads((work / "camera_160.json").read_text())
    results["bounces"] = {}
    for bounces in BOUNCES:
        scene = _scene_with(work / "demo.ply", frame, "GEOMETRY_NODES")
        apply_splat_render_settings(scene, samples=1, transparent_bounces=bounces, engine="CYCLES")
        scene.cycles.device = "CPU"
        results["bounces"][bounces] = _render(scene, work / f"bounces_{bounces}.png")
    (work / "cycles.json").write_text(json.dumps(results))


def eevee_side(work: Path, style: str, samples: int) -> None:
    """Part 3 for one style and sample count; writes work/eevee_<style>_<samples>.json."""
    import_addon_package()
    import bpy

    from yonosplat_addon.splats import apply_splat_render_settings

    # A tiny scene first: its render is the shader compilation, timed apart from the splats'.
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_cube_add()
    scene = bpy.context.scene
    place_camera(scene, json.loads((work / "camera_64.json").read_text()))
    apply_splat_render_settings(scene, samples=1, engine="EEVEE")
    warm_up = _render(scene, work / "warm_up.png")
    scene = _scene_with(work / "demo.ply", json.loads((work / "camera_64.json").read_text()), style)
    apply_splat_render_settings(scene, samples=samples, native=style == "NATIVE", engine="EEVEE")
    seconds = _render(scene, work / f"eevee_{style}_{samples}.png")
    record = {"blender": bpy.app.version_string, "engine": scene.render.engine, "warm_up_s": warm_up,
              "seconds": seconds}
    (work / f"eevee_{style}_{samples}.json").write_text(json.dumps(record))


def redo_side(work: Path) -> None:
    """Part 4, in bpy 5.0.1 with the add-on registered; writes work/redo.json."""
    sys.path.insert(0, str(REPO))
    sys.path.insert(0, str(REPO / "backend"))
    import bpy

    import yonosplat_addon
    from yonosplat_addon import jobs

    yonosplat_addon.register()
    events = []
    jobs.progress_listeners.append(lambda job, stage, fraction: events.append(stage))
    scene_dir = REPO / "backend" / "yonosplat" / "assets" / "samples" / "scene"
    record = {"blender": bpy.app.version_string}
    for label, options in (("first_run", {"splat_style": "GEOMETRY_NODES"}),
                           ("rebuild_at_density_0.5", {"splat_style": "GEOMETRY_NODES", "preview_density": 0.5}),
                           ("rebuild_at_the_panel_density", {"splat_style": "GEOMETRY_NODES"})):
        events.clear()
        start = time.perf_counter()
        bpy.ops.yonosplat.reconstruct(directory=str(scene_dir), **options)
        record[label] = {"seconds": time.perf_counter() - start, "progress_events": len(events), **options}
    (work / "redo.json").write_text(json.dumps(record))


# ---------------------------------------------------------------------- the run

def _blender(python: Path, work: Path, *args, timeout: float | None = None) -> str | None:
    """Runs this file's Blender side; None when it finished, else why not."""
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(work / "user"))
    try:
        done = subprocess.run([str(python), __file__, *args], env=env, timeout=timeout, capture_output=True, text=True)
    except subprocess.TimeoutExpired:
        return f"did not finish in {timeout:.0f} s"
    return None if done.returncode == 0 else f"failed: {done.stderr.strip().splitlines()[-1:]}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--blender", default="5.3.0")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--eevee-timeout", type=float, default=1200)
    parser.add_argument("--skip", nargs="*", default=[], choices=["cycles", "eevee", "redo"])
    args = parser.parse_args()
    python = REPO / ".venv-blender" / args.blender / "bin" / "python"
    if not python.is_file():
        sys.exit(f"no Blender {args.blender} environment: run 'bash tools/setup_blender.sh {args.blender}'")
    sys.path.insert(0, str(REPO / "backend"))
    results_path = RESULTS / "splat_render.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        demo_ply, _ = demo_reconstruction(work, CYCLES_SIZE)
        (work / "demo.ply").write_bytes(demo_ply.read_bytes())
        frames = {}
        for size in (CYCLES_SIZE, BOUNCES_SIZE, EEVEE_SIZE):
            frames[size] = first_camera(demo_ply.parent / "transforms.json", size)
            (work / f"camera_{size[0]}.json").write_text(json.dumps(frames[size]))
        references = {size: rasterized(work / "demo.ply", frame) for size, frame in frames.items()}
        from yonosplat.io.ply import read_ply

        results["demo_gaussians"] = len(read_ply(work / "demo.ply").means)

        if "cycles" not in args.skip:
            failure = _blender(python, work, "--cycles-side", str(work), str(args.rounds))
            if failure:
                sys.exit(f"Cycles part {failure}")
            cycles = json.loads((work / "cycles.json").read_text())
            for style, seconds in cycles["styles"].items():
                cycles["styles"][style] = {"seconds": seconds, "median_s": float(np.median(seconds)),
                                           "psnr_db": psnr_against(work / f"cycles_{style}.png",
                                                                   references[CYCLES_SIZE])}
            cycles["ratio"] = cycles["styles"]["GEOMETRY_NODES"]["median_s"] / cycles["styles"]["NATIVE"]["median_s"]
            cycles["bounces"] = {b: {"seconds": s, "psnr_db": psnr_against(work / f"bounces_{b}.png",
                                                                          references[BOUNCES_SIZE])}
                                 for b, s in cycles["bounces"].items()}
            cycles["load_average"] = os.getloadavg()[0]
            results["cycles"] = cycles

        if "eevee" not in args.skip:
            results["eevee"] = {}
            for style, counts in EEVEE_SAMPLES.items():
                for samples in counts:
                    failure = _blender(python, work, "--eevee-side", str(work), style, str(samples),
                                       timeout=args.eevee_timeout)
                    key = f"{style}_{samples}"
                    if failure:
                        results["eevee"][key] = {"style": style, "samples": samples, "failure": failure}
                        continue
                    record = json.loads((work / f"eevee_{key}.json").read_text())
                    record.update(style=style, samples=samples,
                                  psnr_db=psnr_against(work / f"eevee_{key}.png", references[EEVEE_SIZE]))
                    results["eevee"][key] = record
            results["eevee_load_average"] = os.getloadavg()[0]

        if "redo" not in args.skip:
            failure = _blender(REPO / ".venv" / "bin" / "python", work, "--redo-side", str(work))
            if failure:
                sys.exit(f"redo part {failure}")
            results["redo"] = json.loads((work / "redo.json").read_text())
            results["redo"]["load_average"] = os.getloadavg()[0]
    results["cpu_count"] = os.cpu_count()
    RESULTS.mkdir(parents=True, exist_ok=True)
    results_path.write_text(json.dumps(results, indent=1))
    report = _report(results)
    (RESULTS / "splat_render.md").write_text(report)
    print(report)


def _report(r: dict) -> str:
    rows = ["# Rendering the splat object in Blender", "",
            f"The demo's reconstruction ({r['demo_gaussians']:,} Gaussians), its first camera, CPU only "
            f"({r['cpu_count']} cores; each part gives the load average at its end), under "
            "`apply_splat_render_settings`; PSNR against the backend rasterizer. "
            "Written by `benchmarks/bench_splat_render.py`.", ""]
    if "cycles" in r:
        c = r["cycles"]
        rows += [f"## Cycles ({c['blender']}), {CYCLES_SIZE[0]}x{CYCLES_SIZE[1]}, 4 samples, "
                 f"{c['transparent_bounces']} transparent bounces, alternating, load {c['load_average']:.1f}", "",
                 "| Style | Seconds (each round) | Median (s) | PSNR (dB) |", "|---|---|---|---|"]
        for style, s in c["styles"].items():
            rows.append(f"| {style} | {', '.join(f'{x:.1f}' for x in s['seconds'])} | {s['median_s']:.1f} | "
                        f"{s['psnr_db']:.1f} |")
        rows += ["", f"Geometry Nodes / Native: **{c['ratio']:.1f}x** (the issue's target: at most 3x).", "",
                 f"## Cycles, Geometry Nodes style, {BOUNCES_SIZE[0]}x{BOUNCES_SIZE[1]}, 1 sample: transparent bounces",
                 "", "| Bounces | Seconds | PSNR (dB) |", "|---|---|---|"]
        rows += [f"| {b} | {v['seconds']:.1f} | {v['psnr_db']:.1f} |" for b, v in c["bounces"].items()]
        rows.append("")
    if "eevee" in r:
        rows += [f"## EEVEE, {EEVEE_SIZE[0]}x{EEVEE_SIZE[1]}, a fresh process each, load {r['eevee_load_average']:.1f}", "",
                 "| Style | Samples | Shader warm-up (s) | Render (s) | PSNR (dB) |", "|---|---|---|---|---|"]
        for e in r["eevee"].values():
            if "failure" in e:
                rows.append(f"| {e['style']} | {e['samples']} | | {e['failure']} | |")
            else:
                rows.append(f"| {e['style']} ({e['blender']}) | {e['samples']} | {e['warm_up_s']:.1f} | "
                            f"{e['seconds']:.1f} | {e['psnr_db']:.1f} |")
        rows.append("")
    if "redo" in r:
        d = r["redo"]
        rows += [f"## Reconstruct, then rebuilds from the kept result (bpy {d['blender']}, backend in process, "
                 f"load {d['load_average']:.1f})", "",
                 "| Call | Seconds | Progress events (network runs) |", "|---|---|---|"]
        rows += [f"| {label} ({', '.join(f'{k}={v}' for k, v in rec.items() if k not in ('seconds', 'progress_events'))}) "
                 f"| {rec['seconds']:.2f} | {rec['progress_events']} |"
                 for label, rec in d.items() if isinstance(rec, dict)]
        rows.append("")
    return "\n".join(rows)


if __name__ == "__main__":
    if "--cycles-side" in sys.argv:
        i = sys.argv.index("--cycles-side")
        cycles_side(Path(sys.argv[i + 1]), int(sys.argv[i + 2]))
    elif "--eevee-side" in sys.argv:
        i = sys.argv.index("--eevee-side")
        eevee_side(Path(sys.argv[i + 1]), sys.argv[i + 2], int(sys.argv[i + 3]))
    elif "--redo-side" in sys.argv:
        redo_side(Path(sys.argv[sys.argv.index("--redo-side") + 1]))
    else:
        main()
