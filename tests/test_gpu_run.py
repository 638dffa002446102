"""tools/gpu_run.sh --dry-run: every step of the prepared GPU run (docs/gpu_run.md) on the CPU
at toy sizes, so that the script cannot rot between the rare sessions with a GPU. One step
is made to fail (GPU_RUN_FAIL_STEPS) to show that the others go on and the failure is kept."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FILES = ("gpu_run.json", "gpu_run.md", "gpu_run.log", "model.safetensors", "model.json", "train_val.png")
OPTIONAL = ("train_loss.png",)  # written where matplotlib is installed


def _finite(value, low=-math.inf, high=math.inf) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and low <= value <= high


def test_the_dry_run_writes_every_result(tmp_path):
    out = tmp_path / "out"
    env = dict(os.environ, OUT=str(out), GPU_RUN_PYTHON=sys.executable, GPU_RUN_FAIL_STEPS="gsplat")
    started = time.perf_counter()
    done = subprocess.run(["bash", str(ROOT / "tools" / "gpu_run.sh"), "--dry-run", "--work", str(tmp_path / "work")],
                          capture_output=True, text=True, timeout=900, env=env, cwd=tmp_path)
    seconds = time.perf_counter() - started
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    names = {p.name for p in out.iterdir()}
    assert set(FILES) <= names <= set(FILES + OPTIONAL), names
    assert len(names) <= 8 and all((out / name).stat().st_size < 16 * 2**20 for name in names)  # what comes back
    results = json.loads((out / "gpu_run.json").read_text())
    steps = results["steps"]
    assert results["dry_run"] is True and _finite(results["elapsed_s"], 0, seconds)

    # The injected failure is recorded, and every other step ran to the end.
    assert steps["gsplat"]["status"] == "failed" and "injected" in steps["gsplat"]["error"]
    assert {name: entry["status"] for name, entry in steps.items() if name != "gsplat"} == {
        "backend": "ok", "cuda_tests": "ok", "timing": "ok", "datagen": "ok", "train": "ok", "evaluate": "ok"}

    backend = steps["backend"]
    assert backend["python"] == ".".join(map(str, sys.version_info[:3])) and backend["cuda_available"] is False
    assert backend["packages"]["torch"] and backend["smoke_reconstruction"]["splats"] > 1000

    tests = steps["cuda_tests"]["tests"]  # collected, and skipped for want of CUDA
    assert {case["name"] for case in tests["cases"]} == {"test_network_fp32_on_cuda_matches_the_cpu",
                                                         "test_network_bf16_on_cuda_matches_the_cpu"}
    assert tests["counts"] == {"passed": 0, "failed": 0, "skipped": 2} and tests["exit_code"] == 0

    (row,) = steps["timing"]["rows"]
    assert row["views"] == 2 and _finite(row["best"], 0) and steps["timing"]["size"] == "56x28"

    assert steps["datagen"]["datasets"]["data"]["counts"] == {"test": 1, "train": 2}

    train = steps["train"]
    assert train["steps"] >= 2 and train["scheduled_steps"] >= 2 and _finite(train["loop_seconds"], 0)
    assert _finite(train["last_row"]["loss"], 0) and train["model_under_16_mib"] is True
    assert all(_finite(v, 0, 1e-2) for v in train["fp16_vs_fp32"].values()), train["fp16_vs_fp32"]
    meta = json.loads((out / "model.json").read_text())["meta"]
    assert meta["stored_as"] == "float16" and meta["step"] == train["steps"]

    evaluation = steps["evaluate"]
    assert evaluation["scenes"] == 1
    rows = evaluation["rows"]
    assert _finite(rows["copy nearest context frame"]["psnr"], 5, 60)
    (new,) = [r for name, r in rows.items() if name.startswith("new model")]
    assert _finite(new["psnr"], 3, 60) and _finite(new["ssim"], -1, 1)
    assert all(_finite(new[k], 0, 1) for k in ("auc@5", "auc@10", "auc@20"))

    report = (out / "gpu_run.md").read_text()
    for line in ("| train | ok |", "| gsplat | failed |", "## The paper's timing", "## Training", "## Quality on 1"):
        assert line in report
    log = (out / "gpu_run.log").read_text()
    assert all(f"===== {step} (" in log for step in steps)
    print(f"dry run: {seconds:.0f} s")  # docs/gpu_run.md quotes it
