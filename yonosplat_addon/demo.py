"""The demo: reconstruct the bundled sample scene, save it as a .blend and render it.

    from yonosplat_addon.demo import write_demo
    write_demo("out/demo")        # -> out/demo/scene.blend, out/demo/render.png, out/demo/demo.json

Runs in bpy (module or ``blender -b``) without the add-on being registered. The render
is Cycles on the CPU from the first input camera, 320 px wide, under the splat render
settings (view transform 'Raw', box filter, one sample at each pixel centre, which is
the rasterizer's own sampling; see splats.render_settings). benchmarks/results/
splat_render.md gives its time and fidelity. When the backend's rasterizer is
available, the same view is rasterized too and the PSNR between the two is written to
demo.json.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def samples_dir() -> Path:
    import yonosplat

    return Path(yonosplat.__file__).resolve().parent / "assets" / "samples" / "scene"


def write_demo(out_dir: str | os.PathLike = "out/demo", checkpoint: str | None = None, preset: str | None = None,
               device: str = "auto", render_width: int = 320, samples: int = 1, views: int | None = None) -> dict:
    """Reconstruct the samples into a fresh scene; returns the paths written and a few figures."""
    import bpy

    from . import backend_path, jobs, runner, scene_builder
    from .cli_command import save_blend
    from .splats import apply_splat_render_settings

    backend_path.ensure_backend_importable()
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    inputs = samples_dir()
    if not inputs.is_dir():
        raise FileNotFoundError(f"bundled samples not found at {inputs}; reinstall the backend")

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    # The samples come with their true cameras: use their intrinsics (calibrated mode) and
    # let the model find the poses, the add-on's most common use.
    known = []
    if (inputs / "transforms.json").is_file():
        from .camera_files import read_known_cameras

        known = read_known_cameras(str(inputs / "transforms.json"))
    request = runner.ReconstructionRequest(inputs=[str(inputs)], views=views, known_cameras=known,
                                           use_known_intrinsics=bool(known),
                                           checkpoint=checkpoint, preset=preset, device=device)
    started = time.perf_counter()
    outcome = jobs.ReconstructionJob(request).run_sync()
    reconstruct_s = time.perf_counter() - started
    collection = scene_builder.build_result(scene, outcome, "scene", z_up=True, preview_density=0.2)
    camera = next(o for o in collection.objects if o.type == "CAMERA")
    scene.camera = camera

    apply_splat_render_settings(scene, samples=samples, engine="CYCLES")
    scene.cycles.device = "CPU"
    recon = outcome.reconstruction
    width, height = (int(v) for v in recon.image_sizes[0])
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = max(1, min(100, int(round(100 * render_width / width))))
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGB"

    render_path = out / "render.png"
    blend_path = out / "scene.blend"
    with tempfile.TemporaryDirectory(dir=out) as tmp:
        scene.render.filepath = os.path.join(tmp, "render.png")
        started = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        render_s = time.perf_counter() - started
        shutil.move(os.path.join(tmp, "render.png"), render_path)  # same folder: a rename
    save_blend(str(blend_path))

    summary = {
        "blend": str(blend_path),
        "render": str(render_path),
        "gaussians": recon.num_gaussians,
        "views": recon.num_views,
        "render_size": [scene.render.resolution_x * scene.render.resolution_percentage // 100,
                        scene.render.resolution_y * scene.render.resolution_percentage // 100],
        "cycles_samples": samples,
        "reconstruct_s": round(reconstruct_s, 2),
        "render_s": round(render_s, 2),
    }
    summary.update(_fidelity(render_path, recon))
    from yonosplat.io.atomic import atomic_write

    with atomic_write(out / "demo.json", "w") as handle:
        json.dump(summary, handle, indent=2)
    return summary


def _fidelity(render_path: Path, recon) -> dict:
    """PSNR of the Cycles render against the backend's rasterizer from the same camera."""
    from . import runner

    try:
        from PIL import Image
        value, reference = runner.compare_with_rasterizer(recon, 0, np.asarray(Image.open(render_path).convert("RGB")))
    except ImportError as exc:
        return {"psnr_cycles_vs_rasterizer": None, "psnr_note": f"rasterizer unavailable: {exc}"}
    from yonosplat.io.atomic import atomic_write

    with atomic_write(render_path.with_name("rasterizer.png"), "wb") as handle:
        Image.fromarray(reference).save(handle, format="PNG")
    return {"psnr_cycles_vs_rasterizer": round(value, 2)}
