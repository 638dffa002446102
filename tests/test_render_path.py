"""`yonosplat render --path`: a camera path rendered by the backend rasterizer into numbered
PNGs and an mp4 (PyAV), run as real subprocesses on a small generated scene; and its bad input."""

from __future__ import annotations

from pathlib import Path

import av  # PyAV, pinned in tools/requirements.txt
import numpy as np
import pytest
from PIL import Image

from yonosplat.core.geometry import look_at
from yonosplat.io.cameras import write_transforms
from yonosplat.io.ply import write_ply

from test_edges import one_line_error, yonosplat  # real subprocesses, one-line errors

UP = np.array([0.0, -1.0, 0.0])  # OpenCV world: y down


def write_scene(folder: Path, size=(64, 48), cameras: int = 3) -> tuple[Path, Path]:
    """A few hundred coloured Gaussians around the origin and cameras looking at them."""
    rng = np.random.default_rng(3)
    count = 300
    q = rng.normal(size=(count, 4))
    ply = write_ply(folder / "scene.ply", means=rng.normal(0, 0.5, (count, 3)),
                    scales=rng.uniform(0.03, 0.12, (count, 3)), rotations=q / np.linalg.norm(q, axis=1, keepdims=True),
                    opacities=rng.uniform(0.4, 0.95, count), sh=rng.uniform(0.1, 0.9, (count, 3)))
    angles = np.radians([0, 35, 75, 120, 160][:cameras])
    eyes = np.stack([3.0 * np.sin(angles), np.full(cameras, -0.6), -3.0 * np.cos(angles)], -1)
    c2w = np.stack([look_at(eye, np.zeros(3), UP) for eye in eyes])
    width, height = size
    K = np.array([[55.0, 0, width / 2], [0, 55.0, height / 2], [0, 0, 1]])
    names = [f"{chr(ord('a') + i)}.png" for i in range(cameras)]
    transforms = write_transforms(folder / "transforms.json", c2w, np.repeat(K[None], cameras, 0),
                                  np.tile([width, height], (cameras, 1)), names)
    return ply, transforms


def decode(video: Path) -> list[np.ndarray]:
    with av.open(str(video)) as container:
        return [frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)]


def png(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGB")).astype(np.int16)


def test_a_loop_renders_frames_and_a_video_whose_key_frames_are_the_cameras(tmp_path):
    ply, transforms = write_scene(tmp_path)
    out, plain = tmp_path / "loop", tmp_path / "plain"
    done = yonosplat("render", "--ply", str(ply), "--cameras", str(transforms), "--out", str(out),
                     "--path", "loop", "--frames-per-camera", "4", "--fps", "12", "--device", "cpu")
    assert done.returncode == 0, done.stderr
    assert "12 frames of a 'loop' path" in done.stdout
    assert sorted(p.name for p in out.iterdir()) == [f"frame_{i:04d}.png" for i in range(12)] + ["path.mp4"]

    frames = decode(out / "path.mp4")
    assert len(frames) == 12 and all(frame.shape == (48, 64, 3) for frame in frames)
    with av.open(str(out / "path.mp4")) as container:
        stream = container.streams.video[0]
        assert stream.average_rate == 12 and stream.codec_context.name in ("h264", "mpeg4")
    pngs = [png(out / f"frame_{i:04d}.png") for i in range(12)]
    assert all(image.std() > 5 for image in pngs)  # the splats are in view, not a blank frame
    # The video holds the PNGs in order: each frame is nearest its own PNG (yuv420p keeps colour at half
    # resolution, which costs these tiny, colourful frames a few levels on average).
    for index, frame in enumerate(frames):
        errors = [np.abs(frame.astype(np.int16) - image).mean() for image in pngs]
        assert int(np.argmin(errors)) == index and errors[index] < 8.0, errors

    done = yonosplat("render", "--ply", str(ply), "--cameras", str(transforms), "--out", str(plain),
                     "--device", "cpu")
    assert done.returncode == 0, done.stderr
    for camera, key in zip("abc", (0, 4, 8)):
        difference = np.abs(png(out / f"frame_{key:04d}.png") - png(plain / f"{camera}.png"))
        assert difference.max() <= 1, (camera, difference.max())
    # Between the keys the path moves: frame 2 is none of the cameras.
    assert min(np.abs(pngs[2] - png(plain / f"{c}.png")).mean() for c in "abc") > 1.0


def test_an_open_path_and_an_orbit_at_an_odd_image_size(tmp_path):
    ply, transforms = write_scene(tmp_path, size=(63, 47))
    out = tmp_path / "cameras"
    done = yonosplat("render", "--ply", str(ply), "--cameras", str(transforms), "--out", str(out),
                     "--path", "cameras", "--frames-per-camera", "2", "--device", "cpu")
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.glob("*.png")) == [f"frame_{i:04d}.png" for i in range(5)]
    assert Image.open(out / "frame_0004.png").size == (63, 47)
    frames = decode(out / "path.mp4")
    assert len(frames) == 5 and frames[0].shape == (48, 64, 3)  # yuv420p wants even sides: one edge row/column
    assert np.abs(frames[0][:47, :63].astype(np.int16) - png(out / "frame_0000.png")).mean() < 8.0

    orbit = tmp_path / "orbit"
    done = yonosplat("render", "--ply", str(ply), "--cameras", str(transforms), "--out", str(orbit),
                     "--path", "orbit", "--orbit-frames", "6", "--device", "cpu")
    assert done.returncode == 0, done.stderr
    frames = decode(orbit / "path.mp4")
    assert len(frames) == 6 and len(list(orbit.glob("frame_*.png"))) == 6
    with av.open(str(orbit / "path.mp4")) as container:
        assert container.streams.video[0].average_rate == 24
    # It looks at the splats' centre all the way round: every frame has the scene in the middle.
    for index in range(6):
        image = png(orbit / f"frame_{index:04d}.png")
        assert image[16:32, 24:40].mean() > image.mean() * 0.8


@pytest.mark.parametrize("extra, fragments", [
    (("--path", "loop"), ("--cameras", "required")),
    (("--cameras", "{one}", "--path", "cameras"), ("--path cameras needs at least 2 cameras", "one.json", "has 1")),
    (("--cameras", "{one}", "--path", "loop"), ("--path loop needs at least 2 cameras", "one.json")),
    (("--cameras", "{three}", "--frames-per-camera", "4"), ("--frames-per-camera", "not with no --path")),
    (("--cameras", "{three}", "--path", "loop", "--orbit-frames", "9"), ("--orbit-frames", "--path loop")),
    (("--cameras", "{three}", "--path", "orbit", "--frames-per-camera", "3"), ("--frames-per-camera",)),
    (("--cameras", "{three}", "--path", "loop", "--frames-per-camera", "0"), ("--frames-per-camera", "'0'")),
    (("--cameras", "{three}", "--path", "loop", "--fps", "nan"), ("--fps", "'nan'")),
    (("--cameras", "{three}", "--path", "spiral"), ("--path", "'spiral'", "choose from")),
])
def test_bad_path_input_gives_one_line_and_leaves_the_output_as_it_was(tmp_path, extra, fragments):
    ply, three = write_scene(tmp_path)
    one_folder = tmp_path / "single"
    one_folder.mkdir()
    _, one = write_scene(one_folder, cameras=1)
    one = one.rename(tmp_path / "one.json")
    out = tmp_path / "out"
    out.mkdir()
    (out / "frame_0000.png").write_bytes(b"an earlier run's frame")
    args = [a.format(one=one, three=three) for a in extra]
    one_line_error(yonosplat("render", "--ply", str(ply), "--out", str(out), *args), *fragments)
    assert [p.name for p in out.iterdir()] == ["frame_0000.png"]
    assert (out / "frame_0000.png").read_bytes() == b"an earlier run's frame"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.")]  # no staging folder left


def test_write_mp4_pads_odd_sizes_and_refuses_mixed_sizes(tmp_path):
    from yonosplat.errors import InputError
    from yonosplat.io.video import check_fps, write_mp4

    ramp = np.linspace(0, 255, 33 * 21 * 3).reshape(21, 33, 3).astype(np.uint8)
    assert write_mp4(tmp_path / "a.mp4", [ramp] * 3, fps=29.97) == 3
    frames = decode(tmp_path / "a.mp4")
    assert len(frames) == 3 and frames[0].shape == (22, 34, 3)
    assert np.abs(frames[1][:21, :33].astype(np.int16) - ramp).mean() < 4.0
    with av.open(str(tmp_path / "a.mp4")) as container:
        assert abs(float(container.streams.video[0].average_rate) - 29.97) < 1e-9
    with pytest.raises(InputError, match="frame 1 is 32x21, the first was 33x21"):
        write_mp4(tmp_path / "b.mp4", [ramp, ramp[:, :32]])
    for bad in (0, -1, float("nan"), "x", 5000):
        with pytest.raises(InputError, match="^--fps"):
            check_fps(bad)


def test_path_frames_take_the_first_cameras_size_and_rescale_the_others(tmp_path):
    import argparse

    from yonosplat.commands.render import path_frames
    from yonosplat.io.cameras import cameras_of, read_transforms
    from yonosplat.io.formats import read_splats

    c2w = np.stack([look_at(np.array([0.0, -0.5, -3.0]), np.zeros(3), UP),
                    look_at(np.array([2.0, -0.5, -2.0]), np.zeros(3), UP)])
    K = np.array([[[55.0, 0, 32], [0, 55, 24], [0, 0, 1]], [[110.0, 0, 66], [0, 112, 50], [0, 0, 1]]])
    transforms = write_transforms(tmp_path / "mixed.json", c2w, K, np.array([[64, 48], [128, 96]]), ["a.png", "b.png"])
    ply, _ = write_scene(tmp_path)
    args = argparse.Namespace(path="cameras", cameras=transforms, frames_per_camera=3, orbit_frames=None)
    cameras = path_frames(args, cameras_of(read_transforms(transforms)), read_splats(ply))
    assert len(cameras) == 4 and cameras.names == ["frame_0000", "frame_0001", "frame_0002", "frame_0003"]
    assert (cameras.sizes == [64, 48]).all()
    np.testing.assert_allclose(cameras.K[3], [[55, 0, 33], [0, 56, 25], [0, 0, 1]], atol=1e-9)
    np.testing.assert_allclose(cameras.c2w[3], c2w[1], atol=1e-9)
