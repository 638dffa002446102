"""`yonosplat reconstruct` and friends, run as real subprocesses on real files."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from yonosplat.io.cameras import read_transforms
from yonosplat.io.ply import read_ply

SAMPLES = Path(__file__).resolve().parents[1] / "backend" / "yonosplat" / "assets" / "samples" / "scene"


def yonosplat(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "2"))
    return subprocess.run([sys.executable, "-m", "yonosplat.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


@pytest.fixture(scope="module")
def posed_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("posed")
    done = yonosplat("reconstruct", str(SAMPLES), "--views", "3", "--cameras", str(SAMPLES / "transforms.json"),
                     "--preset", "tiny", "--prune", "0", "--out", str(out))
    assert done.returncode == 0, done.stderr
    return out, done


def test_reconstruct_writes_every_output(posed_run):
    out, done = posed_run
    for name in ("gaussians.ply", "transforms.json", "preview.png", "report.json"):
        assert (out / name).is_file(), name
    assert list((out / "colmap").rglob("images.txt")), "COLMAP text model missing"
    report = json.loads((out / "report.json").read_text())
    assert report["views"] == 3 and report["poses_given"] and report["intrinsics_given"]
    assert report["model_trained"] is False and "untrained" in done.stdout
    cloud = read_ply(out / "gaussians.ply")
    assert len(cloud.means) == report["gaussians"] == 3 * 224 * 224  # --prune 0 keeps one per pixel
    assert {"network_s", "total_s", "model_load_s"} <= set(report["timings"])


def test_cameras_written_are_the_given_ones_in_input_order(posed_run):
    out, _ = posed_run
    given = {Path(f.file_path).name: f for f in read_transforms(SAMPLES / "transforms.json")}
    written = read_transforms(out / "transforms.json")
    names = [Path(f.file_path).name for f in written]
    assert names == sorted(names) and len(names) == 3  # evenly spaced samples, input order
    for frame in written:
        assert np.allclose(frame.c2w, given[Path(frame.file_path).name].c2w, atol=1e-5)
        assert np.allclose(frame.K, given[Path(frame.file_path).name].K, atol=1e-3)


def test_pose_free_run_puts_the_first_camera_at_the_origin(tmp_path):
    done = yonosplat("reconstruct", str(SAMPLES / "view_00.jpg"), str(SAMPLES / "view_03.jpg"),
                     "--preset", "tiny", "--out", str(tmp_path))
    assert done.returncode == 0, done.stderr
    frames = read_transforms(tmp_path / "transforms.json")
    assert [Path(f.file_path).name for f in frames] == ["view_00.jpg", "view_03.jpg"]
    assert np.allclose(frames[0].c2w, np.eye(4), atol=1e-5)
    assert not json.loads((tmp_path / "report.json").read_text())["poses_given"]


def test_bad_inputs_get_clear_errors(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    done = yonosplat("reconstruct", str(tmp_path / "notes.txt"), "--preset", "tiny", "--out", str(tmp_path / "o"))
    assert done.returncode == 2 and "notes.txt" in done.stderr
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    done = yonosplat("reconstruct", str(SAMPLES / "view_00.jpg"), str(tmp_path / "broken.jpg"), "--preset", "tiny",
                     "--out", str(tmp_path / "o"))
    assert done.returncode == 2 and "broken.jpg" in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "o" / "gaussians.ply").exists()
    done = yonosplat("reconstruct", str(tmp_path / "broken.jpg"), "--cameras", str(SAMPLES / "transforms.json"),
                     "--preset", "tiny", "--out", str(tmp_path / "o"))
    assert done.returncode == 2


def test_unmatched_cameras_are_named(tmp_path):
    image = tmp_path / "elsewhere.jpg"
    image.write_bytes((SAMPLES / "view_00.jpg").read_bytes())
    done = yonosplat("reconstruct", str(image), str(SAMPLES / "view_01.jpg"), "--cameras",
                     str(SAMPLES / "transforms.json"), "--preset", "tiny", "--out", str(tmp_path / "o"))
    assert done.returncode == 2 and "elsewhere.jpg" in done.stderr


def test_corrupt_checkpoint_is_reported(tmp_path):
    bad = tmp_path / "model.ckpt"
    bad.write_bytes(b"PK\x03\x04 truncated")
    done = yonosplat("reconstruct", str(SAMPLES / "view_00.jpg"), "--checkpoint", str(bad), "--out", str(tmp_path / "o"))
    assert done.returncode == 2 and "model.ckpt" in done.stderr and "Traceback" not in done.stderr
