"""The Clean Up operators on a 1M-splat object (SH degree 3) in real Blender: seconds per
operator and the process's peak memory, for each splat style a release has.

Run:  .venv/bin/python benchmarks/bench_cleanup_blender.py [--count 1000000] [--versions 5.0.1 5.3.0]
Writes benchmarks/results/cleanup_blender.{json,md}. Each release runs in a child process of
its own bpy (tests/conftest.py's environments); the peak memory is that process's maximum
resident memory during each call above what it held before (Linux's VmHWM, reset before
each call, with the object evaluated as a viewport would and the allocator's free memory
handed back first), beside the size of one copy of the splats' arrays.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# (operator, keyword arguments): each runs on a fresh object
OPERATIONS = (
    ("remove_by_opacity", {"threshold": 0.3}),
    ("remove_by_opacity", {"threshold": 0.3, "preview": True}),
    ("remove_outside", {}),
    ("remove_floaters", {"voxel_size": 0.1}),
    ("decimate", {"percent": 50.0}),
    ("reduce_sh", {"degree": 0}),
    ("apply_splat_transform", {}),
)


def child(count: int, out: Path) -> None:
    """Inside Blender: build, run, time."""
    import ctypes
    import types

    sys.path.insert(0, str(REPO / "backend"))
    package = types.ModuleType("yonosplat_addon")
    package.__path__ = [str(REPO / "yonosplat_addon")]
    sys.modules.setdefault("yonosplat_addon", package)
    import bpy
    import numpy as np

    from yonosplat.core import GaussianScene
    from yonosplat_addon import ops_cleanup
    from yonosplat_addon.splats import build_splats, native_splats_available

    libc = ctypes.CDLL("libc.so.6")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    ops_cleanup.register()
    rng = np.random.default_rng(0)
    q = rng.normal(size=(count, 4)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    scene = GaussianScene(means=rng.uniform(-5, 5, (count, 3)).astype(np.float32),
                          scales=rng.uniform(0.002, 0.05, (count, 3)).astype(np.float32), rotations=q,
                          opacities=rng.uniform(0.02, 0.98, count).astype(np.float32),
                          sh=(rng.normal(size=(count, 16, 3)) * 0.1).astype(np.float32))
    copy_mb = sum(getattr(scene, name).nbytes for name in GaussianScene.PER_GAUSSIAN) / 2**20
    bpy.ops.object.empty_add(type="CUBE", radius=3.0)
    box = bpy.context.active_object
    rows = []
    for style in ["GEOMETRY_NODES"] + (["NATIVE"] if native_splats_available() else []):
        for operator, arguments in OPERATIONS:
            obj = build_splats("bench", bpy.context.scene.collection, scene, style=style)
            obj.matrix_world = ((1, 0, 0, 0.1), (0, 0, -1, 0.2), (0, 1, 0, 0.3), (0, 0, 0, 1))
            for other in bpy.context.scene.objects:  # the objects left: the box and this one
                other.select_set(other == obj or other == box)
            bpy.context.view_layer.objects.active = obj
            if operator == "remove_outside":
                arguments = {"bounds": box.name}
            # As in a session: the object drawn (its evaluated copy exists), and no freed memory
            # left in the allocator for the call to reuse unseen (the previous object's).
            bpy.context.evaluated_depsgraph_get()
            libc.malloc_trim(0)
            Path("/proc/self/clear_refs").write_text("5")  # Linux: the peak (VmHWM) restarts from now
            before = _memory_mb("VmRSS")
            start = time.perf_counter()
            result = getattr(bpy.ops.yonosplat, operator)(**arguments)
            seconds = time.perf_counter() - start
            rows.append({"style": style, "operator": operator, "arguments": arguments, "seconds": seconds,
                         "result": sorted(result), "extra_peak_mb": _memory_mb("VmHWM") - before})
            print(rows[-1], flush=True)
            data = obj.data
            bpy.data.objects.remove(obj)
            (bpy.data.pointclouds if style == "NATIVE" else bpy.data.meshes).remove(data)
    out.write_text(json.dumps({"blender": bpy.app.version_string, "count": count, "one_copy_mb": copy_mb,
                               "rows": rows}))
    ops_cleanup.unregister()  # bpy 4.5 hangs at exit while an operator class is still registered


def _memory_mb(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no {field} in /proc/self/status")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=1_000_000)
    parser.add_argument("--versions", nargs="+", default=["4.5.18", "5.0.1", "5.3.0"])
    parser.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return child(args.count, args.child)
    sys.path.insert(0, str(REPO / "tests"))
    from conftest import blender_python

    results = []
    for version in args.versions:
        out = REPO / "benchmarks" / "results" / f".cleanup_blender_{version}.json"
        subprocess.run([blender_python(version), __file__, "--child", str(out), "--count", str(args.count)],
                       check=True, timeout=3600)
        results.append(json.loads(out.read_text()))
        out.unlink()
    lines = ["# Clean Up operators on a 1M-splat object", "",
             f"{results[0]['count']:,} splats of SH degree 3 (one copy of their arrays: "
             f"{results[0]['one_copy_mb']:.0f} MB); `benchmarks/bench_cleanup_blender.py`, {time.strftime('%Y-%m-%d')}. "
             "Seconds for the operator call (read, filter, edit); extra memory: the process's peak resident "
             "memory during the call above what it held before it, with the object evaluated first as a viewport "
             "would (its evaluated copy shares the arrays) and the allocator's free memory handed back. Each "
             "operator runs on a fresh object.", "",
             "| Blender | style | operator | seconds | extra peak memory (MB) |", "|---|---|---|---|---|"]
    for result in results:
        for row in result["rows"]:
            label = row["operator"] + (" (preview)" if row["arguments"].get("preview") else "")
            lines.append(f"| {result['blender']} | {row['style']} | {label} | {row['seconds']:.2f} | "
                         f"{row['extra_peak_mb']:.0f} |")
    (REPO / "benchmarks" / "results" / "cleanup_blender.json").write_text(json.dumps(results, indent=1))
    (REPO / "benchmarks" / "results" / "cleanup_blender.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
