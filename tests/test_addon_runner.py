"""The add-on's runner in worker-process mode, from a Python that has neither Pillow nor
OpenCV (as a bare Blender can be): image files go to a real worker as bytes."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from PIL import Image


def test_worker_mode_needs_no_image_libraries_in_blender(tmp_path, repo_root):
    rng = np.random.default_rng(0)
    for i in range(2):
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(tmp_path / f"img_{i}.png")
    (tmp_path / "notes.txt").write_text("not an image")  # ignored when listing the folder
    worker = f"{sys.executable} -m yonosplat.worker --preset tiny --device cpu"
    code = (
        "import json, sys\n"
        "sys.modules['cv2'] = None; sys.modules['PIL'] = None  # unavailable, as in a bare Blender\n"
        "from yonosplat_addon import backend_path, runner\n"
        "stages = []\n"
        f"req = runner.ReconstructionRequest(inputs=[{str(tmp_path)!r}], backend_mode='SUBPROCESS', worker_command={worker!r})\n"
        "out = runner.run(req, progress=lambda stage, fraction: stages.append(stage))\n"
        "runner.close_workers()\n"
        "print(json.dumps({'missing': backend_path.missing_modules_for_images(), 'names': out.names,\n"
        "    'paths': out.image_paths, 'views': out.reconstruction.num_views, 'gaussians': out.reconstruction.num_gaussians,\n"
        "    'torch': 'torch' in sys.modules, 'stages': stages}))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(repo_root),
                            timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    record = json.loads(result.stdout.strip().splitlines()[-1])
    assert sorted(record["missing"]) == ["PIL", "cv2"]
    assert record["names"] == ["img_0.png", "img_1.png"] and record["views"] == 2
    assert record["paths"] == [str(tmp_path / "img_0.png"), str(tmp_path / "img_1.png")]
    assert record["gaussians"] > 0
    assert record["torch"] is False  # the model ran in the worker, not here
    assert "starting worker" in record["stages"]
