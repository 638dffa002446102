"""`yonosplat make-data` end to end: real Blender (bpy) renders in a child process,
real files in both formats, read back with the project's own readers."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from yonosplat.data import nerfstudio, re10k
from yonosplat.data.dataset import SamplingConfig, ViewDataset
from yonosplat_datagen import camera_paths  # numpy only (the package's bpy modules are not imported)

CLI = [sys.executable, "-m", "yonosplat.cli", "make-data"]
TINY = ["--scenes", "1", "--frames", "4", "--size", "64", "--samples", "4", "--seed", "3", "--test-fraction", "0"]



def _run(args, timeout=300):
    return subprocess.run(CLI + args, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("made") / "data"
    result = _run(["--out", str(out), *TINY])
    assert result.returncode == 0, result.stderr[-3000:]
    return out, result


def test_make_data_writes_both_formats_that_load_back(tiny_dataset):
    out, result = tiny_dataset
    key = "synth_s3_00000"
    assert "rendering" in result.stderr  # the tqdm bar
    index = re10k.read_index(out / "re10k" / "train")
    assert list(index) == [key]
    example = re10k.read_chunk(out / "re10k" / "train" / index[key])[0]
    chunk_scene = re10k.record_from_example(example)
    ns_scene = nerfstudio.read_scene(out / "nerfstudio" / "train" / key)
    assert chunk_scene.num_frames == ns_scene.num_frames == 4
    np.testing.assert_allclose(ns_scene.c2w, chunk_scene.c2w, atol=1e-4)
    np.testing.assert_allclose(ns_scene.intrinsics, chunk_scene.intrinsics, atol=1e-6)
    for i in range(4):
        image = chunk_scene.load_image(i)
        assert image.shape == (64, 64, 3)
        np.testing.assert_array_equal(image, ns_scene.load_image(i))
        assert 10 < image.mean() < 245 and image.std() > 8, f"frame {i} looks blank"
    # Consecutive frames differ (the camera moves) but not completely (they overlap).
    a, b = chunk_scene.load_image(0).astype(float), chunk_scene.load_image(1).astype(float)
    assert 1.0 < np.abs(a - b).mean()
    summary = json.loads((out / "make_data.json").read_text())
    assert summary["scenes"] == 1 and summary["last_run"]["rendered_scenes"] == 1
    assert not (out / ".renders").exists()
    assert not list(out.rglob("*.tmp")) and not list(out.rglob("*.partial"))
    # Both layouts feed the training dataset.
    sample = ViewDataset([out / "re10k", out / "nerfstudio"], SamplingConfig(
        image_size=(32, 32), min_context=2, max_context=3, num_targets=2, min_frame_gap=1, max_frame_gap=3))[1]
    assert sample["context_images"].shape[1:] == (3, 32, 32)


def test_make_data_writes_cycles_depth_maps_that_agree_with_the_cameras(tiny_dataset):
    """Each frame's Cycles depth pass lands in both formats (chunk `depths`, nerfstudio
    `depth_file_path`), and the depth one view records agrees with where another view's
    depth and camera put the same surfaces: the depth is z along the camera axis, in the
    poses' units, with rows top-down like the images."""
    from depth_checks import cross_view_depth_disagreement

    out, _ = tiny_dataset
    key = "synth_s3_00000"
    chunk_scene = re10k.record_from_example(re10k.read_chunk(next((out / "re10k" / "train").glob("*.torch")))[0])
    ns_scene = nerfstudio.read_scene(out / "nerfstudio" / "train" / key)
    assert chunk_scene.has_depth and ns_scene.has_depth
    chunk_depth, ns_depth = np.stack(chunk_scene.depths(range(4))), np.stack(ns_scene.depths(range(4)))
    assert chunk_depth.shape == ns_depth.shape == (4, 64, 64)
    np.testing.assert_allclose(chunk_depth, ns_depth, rtol=2e-3)  # the chunks keep float16
    assert (ns_depth > 0).mean() > 0.95 and 0.1 < np.median(ns_depth) < 100
    for root in (out / "re10k", out / "nerfstudio" / "train" / key):
        sample = ViewDataset(root, SamplingConfig(image_size=(64, 64), min_context=2, max_context=2, num_targets=1,
                                                  min_frame_gap=1, max_frame_gap=1, flip_probability=0.0))[0]
        disagreement = cross_view_depth_disagreement(sample)
        assert disagreement < 0.05, f"{root}: median relative depth disagreement {disagreement:.3f}"


def test_same_seed_gives_same_scene_and_cameras(tiny_dataset):
    """Rebuild the scene in fresh processes (no rendering): cameras equal the rendered
    dataset's, objects and materials repeat; another seed gives another scene."""
    out, _ = tiny_dataset
    script = (
        "import json, sys, bpy\n"
        "from yonosplat_datagen.generate import scene_rng\n"
        "from yonosplat_datagen.scene import build_random_scene\n"
        "for seed in map(int, sys.argv[1:]):\n"
        "    spec = build_random_scene(scene_rng(seed, 0), 4, 64, 64)\n"
        "    objects = sorted((o.name, [round(x, 6) for x in o.location], [m.name for m in getattr(o.data, 'materials', [])])"
        " for o in bpy.data.objects)\n"
        "    textured = all(any(n.type.startswith('TEX_') for n in m.node_tree.nodes) for m in bpy.data.materials)\n"
        "    sky = [n.type for n in bpy.context.scene.world.node_tree.nodes]\n"
        "    print('RESULT' + json.dumps({'c2w': spec.c2w.tolist(), 'K': spec.K.tolist(), 'objects': objects,\n"
        "                                 'textured': textured, 'sky': sorted(sky)}))\n"
    )

    def build(*seeds):
        done = subprocess.run([sys.executable, "-c", script, *map(str, seeds)], capture_output=True, text=True,
                              timeout=120)
        assert done.returncode == 0, done.stderr[-2000:]
        return [json.loads(x[len("RESULT"):]) for x in done.stdout.splitlines() if x.startswith("RESULT")]

    (first,), (second, other) = build(3), build(3, 4)  # two processes: nothing carried over
    assert first == second
    # Every surface is textured (not a flat colour), and the sky is one of the studio photographs.
    assert first["textured"] and other["textured"] and "TEX_ENVIRONMENT" in first["sky"]
    assert first["c2w"] != other["c2w"]
    rendered = nerfstudio.read_scene(out / "nerfstudio" / "train" / "synth_s3_00000")
    np.testing.assert_allclose(rendered.c2w, np.array(first["c2w"]), atol=1e-6)


def test_second_run_skips_scenes_already_there(tiny_dataset):
    out, _ = tiny_dataset
    chunk = out / "re10k" / "train" / "000000.torch"
    before = chunk.stat().st_mtime_ns
    result = _run(["--out", str(out), *TINY], timeout=60)
    assert result.returncode == 0, result.stderr
    assert "already" in result.stderr
    assert chunk.stat().st_mtime_ns == before


def test_bad_arguments_get_clear_errors(tmp_path):
    result = _run(["--out", str(tmp_path / "x"), "--scenes", "0", "--frames", "1"], timeout=60)
    assert result.returncode == 2
    assert "--scenes must be at least 1" in result.stderr and "--frames must be at least 2" in result.stderr


@pytest.mark.parametrize("module", ["bpy", "yonosplat_datagen"])
def test_python_without_bpy_or_the_generator_gets_clear_error(tmp_path, monkeypatch, capsys, module):
    # Stand in for an interpreter without the bpy wheel or the generator package: only that lookup fails.
    import importlib.util

    from yonosplat import cli

    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == module else real_find_spec(name, *a))
    assert cli.main(["make-data", "--out", str(tmp_path / "x"), "--scenes", "1"]) == 2
    err = capsys.readouterr().err
    assert f"{module} is not importable in" in err
    assert "yonosplat-datagen" in err and "bpy==5.0.1" in err and "--engine raycast needs neither" in err
    assert not (tmp_path / "x").exists()


def test_extending_with_other_settings_is_refused(tiny_dataset):
    out, _ = tiny_dataset
    result = _run(["--out", str(out), *TINY[:2], "--frames", "6", *TINY[4:]], timeout=60)
    assert result.returncode == 2 and "--frames 4 (now 6)" in result.stderr


def test_test_split_is_spread_and_stable_when_extending():
    from yonosplat.commands.make_data import split_for

    assert [i for i in range(30) if split_for(i, 0.1) == "test"] == [9, 19, 29]
    assert all(split_for(i, 0.0) == "train" and split_for(i, 1.0) == "test" for i in range(50))
    assert sum(split_for(i, 0.25) == "test" for i in range(400)) == 100


def test_ctrl_c_stops_the_renderer_and_leaves_consistent_files(tmp_path):
    out = tmp_path / "data"
    # Far more scenes than can render before the interrupt, even on an idle machine.
    args = ["--out", str(out), "--scenes", "60", "--frames", "3", "--size", "48", "--samples", "2",
            "--chunk-size", "1", "--test-fraction", "0", "--format", "re10k"]
    # A shell that runs the suite in the background leaves SIGINT ignored, and children inherit
    # that; give the CLI the default disposition so Ctrl-C reaches it as it would from a terminal.
    process = subprocess.Popen(CLI + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    index = out / "re10k" / "train" / "index.json"
    deadline = time.monotonic() + 240
    while not index.exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    assert index.exists(), "no chunk was written in time"
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr[-2000:]
    assert "cancelled" in stderr
    mapping = re10k.read_index(out / "re10k" / "train")
    chunks = sorted(p.name for p in (out / "re10k" / "train").glob("*.torch"))
    assert 1 <= len(mapping) < 60 and sorted(set(mapping.values())) == chunks
    for name in chunks:
        re10k.read_chunk(out / "re10k" / "train" / name)  # every chunk complete
    assert not list(out.rglob("*.tmp")) and not (out / ".renders").exists()
    # No renderer left running: the child's staging folder is gone and nothing recreates it.
    time.sleep(1.0)
    assert not (out / ".renders").exists()


# ----------------------------------------------------------------- camera paths (numpy only)


def _assert_rigid(poses):
    rot = poses[:, :3, :3]
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-9)


def test_walkthrough_moves_forward_inside_the_room():
    rng = np.random.default_rng(0)
    lo, hi = np.array([-3.0, -2.0, 0.0]), np.array([3.0, 2.0, 2.8])
    for _ in range(10):
        poses = camera_paths.walkthrough(rng, lo, hi, 24)
        _assert_rigid(poses)
        centres = poses[:, :3, 3]
        assert np.all(centres >= lo) and np.all(centres <= hi)
        assert 0.7 < np.linalg.norm(centres[-1] - centres[0]) < 2.7
        # RE10K-like: small rotation between the ends, camera upright (image y points down).
        rel = poses[0, :3, :3].T @ poses[-1, :3, :3]
        assert np.degrees(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1))) < 45
        assert np.all(poses[:, 2, 1] < -0.9)


def test_orbit_looks_at_its_centre():
    rng = np.random.default_rng(1)
    centre = np.array([0.5, -0.2, 0.6])
    poses = camera_paths.orbit(rng, centre, 4.0, 30, min_height=0.3)
    _assert_rigid(poses)
    to_centre = centre - poses[:, :3, 3]
    cosines = np.einsum("ij,ij->i", to_centre / np.linalg.norm(to_centre, axis=1, keepdims=True), poses[:, :3, 2])
    assert np.all(cosines > 0.98)
    assert np.all(poses[:, 2, 3] >= 0.3)
    azimuth = np.unwrap(np.arctan2(*(poses[:, :2, 3] - centre[:2]).T[::-1]))
    assert np.degrees(abs(azimuth[-1] - azimuth[0])) > 50


def test_intrinsics_match_field_of_view():
    k = camera_paths.intrinsics_for_fov(224, 160, 90.0)
    np.testing.assert_allclose(k, [[112, 0, 112], [0, 112, 80], [0, 0, 1]], atol=1e-9)


def test_a_render_folder_with_wrong_depth_maps_is_named(tmp_path):
    from yonosplat.data.packing import read_depth_maps
    from yonosplat.errors import InputError

    meta = {"frames": ["frame_0000.png", "frame_0001.png"], "depths": ["depth_0000.npy", "depth_0001.npy"],
            "width": 8, "height": 6}
    np.save(tmp_path / "depth_0000.npy", np.ones((6, 8), np.float32))
    np.save(tmp_path / "depth_0001.npy", np.ones((8, 6), np.float32))  # transposed
    with pytest.raises(InputError, match=f"render folder {tmp_path}.*delete the folder"):
        read_depth_maps(tmp_path, meta)
    np.save(tmp_path / "depth_0001.npy", np.full((6, 8), 2.0, np.float32))
    assert read_depth_maps(tmp_path, meta).shape == (2, 6, 8)
    assert read_depth_maps(tmp_path, {**meta, "depths": []}) is None  # Blender before 5.0: no depth
    (tmp_path / "depth_0001.npy").write_bytes(b"truncated")
    with pytest.raises(InputError, match="cannot be read"):
        read_depth_maps(tmp_path, meta)


def test_scene_names_match_the_generator():
    from yonosplat_datagen.generate import scene_key as generator_key

    from yonosplat.commands.make_data import scene_key

    assert scene_key(7, 12) == generator_key(7, 12) == "synth_s7_00012"
