"""The kept result Reconstruct's redo rebuilds (yonosplat_addon/redo_cache.py): what makes two
requests the same run, and which result an operator's recorded id finds. No Blender data
is touched, so plain pytest runs it (bpy 5.0.1 of .venv is importable for the package)."""

from __future__ import annotations

import os

import pytest

from yonosplat.weights import OFFICIAL_FILES
from yonosplat_addon import redo_cache, runner


@pytest.fixture
def images(tmp_path, monkeypatch):
    monkeypatch.setenv("YONOSPLAT_HOME", str(tmp_path / "home"))  # no official weights downloaded
    folder = tmp_path / "images"
    folder.mkdir()
    for i in range(2):
        (folder / f"view_{i}.png").write_bytes(b"not decoded here %d" % i)
    yield folder
    redo_cache.clear()


def _request(folder, **options) -> runner.ReconstructionRequest:
    return runner.ReconstructionRequest(inputs=[str(folder)], **options)


def _outcome() -> runner.ReconstructionOutcome:
    return runner.ReconstructionOutcome(reconstruction=None, names=[], image_paths=[])  # kept, never read here


def test_the_same_run_finds_the_kept_result_and_the_prune_threshold_does_not_matter(images):
    outcome = _outcome()
    result_id = redo_cache.remember(_request(images, prune_threshold=0.0), outcome)
    found = redo_cache.recall(_request(images, prune_threshold=0.3))
    assert found is not None and found[0] == result_id and found[1] is outcome


@pytest.mark.parametrize("change", ["views", "device", "preset", "an input on disk", "a new input"])
def test_anything_that_decides_the_network_result_is_another_run(images, change):
    redo_cache.remember(_request(images), _outcome())
    options = {"views": {"views": 3}, "device": {"device": "cpu"}, "preset": {"preset": "tiny"}}.get(change, {})
    if change == "an input on disk":
        first = images / "view_0.png"
        stat = first.stat()
        os.utime(first, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    if change == "a new input":
        (images / "view_2.png").write_bytes(b"another")
    assert redo_cache.recall(_request(images, **options)) is None


def test_downloading_the_official_weights_makes_the_default_model_another_run(images, tmp_path):
    redo_cache.remember(_request(images), _outcome())
    official = tmp_path / "home" / "weights" / OFFICIAL_FILES["re10k"]
    official.parent.mkdir(parents=True)
    official.write_bytes(b"weights")
    assert redo_cache.recall(_request(images)) is None


def test_a_known_camera_with_another_sensor_fit_is_another_run(images):
    # At a square size both fits give the same K: the key must hold the camera's own settings.
    redo_cache.remember(_request(images, known_cameras=[_snapshot("AUTO")]), _outcome())
    assert redo_cache.recall(_request(images, known_cameras=[_snapshot("AUTO")])) is not None
    assert redo_cache.recall(_request(images, known_cameras=[_snapshot("VERTICAL")])) is None


def _snapshot(sensor_fit: str):
    from yonosplat_addon.scene_cameras import CameraSnapshot

    identity = tuple(tuple(float(i == j) for j in range(4)) for i in range(4))
    return CameraSnapshot(name="view_0.png", matrix_world=identity, lens=50.0, sensor_width=36.0, sensor_height=36.0,
                          sensor_fit=sensor_fit, shift_x=0.0, shift_y=0.0)


def test_an_operator_finds_only_the_result_it_recorded(images):
    first = redo_cache.remember(_request(images), _outcome())
    assert redo_cache.kept(first) is not None
    second = redo_cache.remember(_request(images, views=3), _outcome())
    assert second != first
    assert redo_cache.kept(first) is None and redo_cache.kept(second) is not None
    redo_cache.clear()
    assert redo_cache.kept(second) is None
