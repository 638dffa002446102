"""Image and video input: real files written with PIL and OpenCV, read back by yonosplat.io.images."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from yonosplat.errors import InputError
from yonosplat.io import images as io_images
from yonosplat.io.images import collect_inputs, load_image, load_images

RED, BLUE = (255, 0, 0), (0, 0, 255)


def write_png(path: Path, array: np.ndarray, mode: str | None = None) -> Path:
    Image.fromarray(array, mode=mode).save(path)
    return path


# --------------------------------------------------------------------------- load_image


def test_exif_orientation_is_applied(tmp_path):
    # Stored 40 wide x 20 high: left half red, right half blue. Orientation 6 means
    # "rotate 90 degrees clockwise to display", so upright it is 20 wide x 40 high with
    # the stored left edge (red) at the top.
    stored = np.zeros((20, 40, 3), np.uint8)
    stored[:, :20] = RED
    stored[:, 20:] = BLUE
    exif = Image.Exif()
    exif[0x0112] = 6
    path = tmp_path / "rotated.jpg"
    Image.fromarray(stored).save(path, exif=exif, quality=95)

    upright = load_image(path)
    assert upright.shape == (40, 20, 3) and upright.dtype == np.uint8
    assert np.abs(upright[5, 10].astype(int) - RED).max() < 40
    assert np.abs(upright[35, 10].astype(int) - BLUE).max() < 40


def test_grayscale_becomes_three_equal_channels(tmp_path):
    gray = np.arange(12 * 16, dtype=np.uint8).reshape(12, 16)
    rgb = load_image(write_png(tmp_path / "gray.png", gray))
    assert rgb.shape == (12, 16, 3)
    for channel in range(3):
        np.testing.assert_array_equal(rgb[..., channel], gray)


def test_rgba_is_composited_onto_white(tmp_path):
    rgba = np.zeros((4, 4, 4), np.uint8)
    rgba[0, 0] = (10, 20, 30, 255)  # opaque: its own colour
    rgba[0, 1] = (10, 20, 30, 0)  # transparent: white
    rgba[0, 2] = (0, 0, 0, 128)  # half: mid grey
    rgb = load_image(write_png(tmp_path / "rgba.png", rgba))
    assert rgb.shape == (4, 4, 3)
    np.testing.assert_array_equal(rgb[0, 0], (10, 20, 30))
    np.testing.assert_array_equal(rgb[0, 1], (255, 255, 255))
    assert np.all(np.abs(rgb[0, 2].astype(int) - 127) <= 1)


def test_gray_alpha_and_palette_transparency(tmp_path):
    la = np.zeros((3, 3, 2), np.uint8)
    la[..., 0] = 50
    la[0, 0, 1] = 255
    rgb = load_image(write_png(tmp_path / "la.png", la, mode="LA"))
    np.testing.assert_array_equal(rgb[0, 0], (50, 50, 50))
    np.testing.assert_array_equal(rgb[1, 1], (255, 255, 255))

    palette = Image.new("P", (3, 2))
    palette.putpalette([200, 0, 0, 0, 200, 0] + [0] * (256 * 3 - 6))
    palette.putpixel((0, 0), 0)
    palette.putpixel((1, 0), 1)
    palette.putpixel((2, 0), 1)
    palette.info["transparency"] = 1  # colour 1 (green) is transparent
    path = tmp_path / "palette.png"
    palette.save(path, transparency=1)
    rgb = load_image(path)
    np.testing.assert_array_equal(rgb[0, 0], (200, 0, 0))
    np.testing.assert_array_equal(rgb[0, 1], (255, 255, 255))


@pytest.mark.parametrize("suffix", [".png", ".tif"])
def test_16_bit_images_are_scaled_to_8_bit(tmp_path, suffix):
    rng = np.random.default_rng(0)
    bgr16 = rng.integers(0, 65536, size=(10, 14, 3), dtype=np.uint16)
    bgr16[0, 0] = (65535, 0, 30000)
    colour_path = tmp_path / f"colour16{suffix}"
    gray_path = tmp_path / f"gray16{suffix}"
    assert cv2.imwrite(str(colour_path), bgr16) and cv2.imwrite(str(gray_path), bgr16[..., 0])

    expected = bgr16[..., ::-1].astype(np.float64) / 257.0  # OpenCV writes BGR
    colour = load_image(colour_path)
    assert colour.dtype == np.uint8 and colour.shape == (10, 14, 3)
    assert np.abs(colour - expected).max() <= 1.0
    np.testing.assert_array_equal(colour[0, 0], (117, 0, 255))  # 30000/257 = 116.7

    gray = load_image(gray_path)
    assert gray.dtype == np.uint8
    assert np.abs(gray[..., 1] - bgr16[..., 0] / 257.0).max() <= 1.0


def test_encoded_bytes_decode_like_files(tmp_path):
    rgba = np.zeros((6, 8, 4), np.uint8)
    rgba[..., 0] = 200
    rgba[:3, :, 3] = 255  # top half opaque red, bottom half transparent
    path = write_png(tmp_path / "half.png", rgba)
    from_bytes = io_images.load_image_bytes(path.read_bytes(), "half.png")
    np.testing.assert_array_equal(from_bytes, load_image(path))
    np.testing.assert_array_equal(from_bytes[5, 0], (255, 255, 255))
    with pytest.raises(InputError, match="upload 3"):
        io_images.load_image_bytes(b"nope", "upload 3")


def test_corrupt_and_truncated_files_raise_naming_them(tmp_path):
    garbage = tmp_path / "garbage.jpg"
    garbage.write_bytes(b"this is not a jpeg" * 20)
    with pytest.raises(InputError, match="garbage.jpg"):
        load_image(garbage)

    good = tmp_path / "good.jpg"
    Image.fromarray(np.random.default_rng(1).integers(0, 255, (64, 64, 3), dtype=np.uint8)).save(good)
    truncated = tmp_path / "truncated.jpg"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(InputError, match="truncated.jpg"):
        load_image(truncated)


def test_load_images_lists_every_unreadable_file_once(tmp_path):
    good = [write_png(tmp_path / f"ok{i}.png", np.full((5, 5, 3), i * 40, np.uint8)) for i in range(2)]
    bad = [tmp_path / "broken_a.png", tmp_path / "broken_b.jpg"]
    for path in bad:
        path.write_bytes(b"\x00\x01 broken")
    with pytest.raises(InputError) as caught:
        load_images(collect_inputs([good[0], bad[0], good[1], bad[1]]))
    message = str(caught.value)
    assert "broken_a.png" in message and "broken_b.jpg" in message
    assert "ok0.png" not in message and "ok1.png" not in message
    assert "2 of 4" in message

    arrays, names = load_images(collect_inputs(good))
    assert names == ["ok0.png", "ok1.png"]
    assert [int(a[0, 0, 0]) for a in arrays] == [0, 40]


# --------------------------------------------------------------------------- collect_inputs


def test_folder_is_natural_sorted_and_skips_hidden_and_non_images(tmp_path):
    folder = tmp_path / "shots"
    folder.mkdir()
    for name in ["img10.png", "img2.png", "IMG1.png", ".hidden.png", "img3.jpg"]:
        write_png(folder / name, np.zeros((2, 2, 3), np.uint8))
    (folder / "notes.txt").write_text("not an image")
    (folder / "sub").mkdir()
    write_png(folder / "sub" / "img0.png", np.zeros((2, 2, 3), np.uint8))

    names = [s.name for s in collect_inputs([folder])]
    assert names == ["IMG1.png", "img2.png", "img3.jpg", "img10.png"]


def test_views_picks_evenly_spaced_images_in_order(tmp_path):
    paths = [write_png(tmp_path / f"v{i}.png", np.zeros((2, 2, 3), np.uint8)) for i in range(10)]
    names = [s.name for s in collect_inputs(paths, views=4)]
    assert names == ["v0.png", "v3.png", "v6.png", "v9.png"]
    assert len(collect_inputs(paths, views=20)) == 10
    with pytest.raises(InputError, match="views"):
        collect_inputs(paths, views=0)


def test_unknown_type_missing_path_and_empty_folder(tmp_path):
    notes = tmp_path / "notes.xyz"
    notes.write_text("x")
    with pytest.raises(InputError) as caught:
        collect_inputs([notes])
    assert "notes.xyz" in str(caught.value) and ".png" in str(caught.value) and ".mp4" in str(caught.value)

    with pytest.raises(InputError, match="missing.png"):
        collect_inputs([tmp_path / "missing.png"])

    empty = tmp_path / "empty_folder"
    empty.mkdir()
    with pytest.raises(InputError, match="empty_folder"):
        collect_inputs([empty])


def write_numbered_video(path: Path, frames: int, size=(64, 48)) -> None:
    """Frame i is a flat grey of level 10*i, so a decoded frame tells its own index."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, size)
    assert writer.isOpened()
    for i in range(frames):
        writer.write(np.full((size[1], size[0], 3), 10 * i, np.uint8))
    writer.release()


def test_video_frames_are_sampled_uniformly_and_decoded(tmp_path):
    clip = tmp_path / "clip.avi"
    write_numbered_video(clip, frames=20)

    sources = collect_inputs([clip], views=5)
    indices = [s.frame_index for s in sources]
    assert indices[0] == 0 and indices[-1] == 19 and len(indices) == 5
    assert all(3 <= b - a <= 6 for a, b in zip(indices, indices[1:]))
    assert sources[1].name == f"clip.avi#frame{indices[1]:04d}"

    arrays, names = load_images(sources)
    for index, frame in zip(indices, arrays):
        assert frame.shape == (48, 64, 3)
        assert abs(float(frame.mean()) - 10 * index) < 3
    # One frame loaded on its own gives the same picture.
    np.testing.assert_array_equal(sources[2].load(), arrays[2])

    assert len(collect_inputs([clip])) == io_images.DEFAULT_VIDEO_FRAMES


def test_folder_plus_video_keeps_input_order(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    write_png(folder / "a.png", np.zeros((4, 4, 3), np.uint8))
    clip = tmp_path / "walk.avi"
    write_numbered_video(clip, frames=6)
    names = [s.name for s in collect_inputs([folder, clip], views=None)]
    assert names[0] == "a.png" and len(names) == 1 + 6
    assert names[1:] == [f"walk.avi#frame{i:04d}" for i in range(6)]


def test_undecodable_video_names_the_file(tmp_path):
    fake = tmp_path / "broken.mp4"
    fake.write_bytes(b"\x00" * 4096)
    with pytest.raises(InputError, match="broken.mp4"):
        collect_inputs([fake])


def test_bundled_samples_are_loadable_with_matching_cameras():
    samples = Path(io_images.__file__).resolve().parent.parent / "assets" / "samples" / "scene"
    if not samples.is_dir():
        pytest.skip("sample images not generated yet (tools/make_sample_images.py)")
    sources = collect_inputs([samples])
    arrays, names = load_images(sources)
    transforms = json.loads((samples / "transforms.json").read_text())
    frame_names = [Path(frame["file_path"]).name for frame in transforms["frames"]]
    assert names == frame_names and len(names) == 6
    for array in arrays:
        assert array.shape == (transforms["h"], transforms["w"], 3)
    total = sum(p.stat().st_size for p in samples.iterdir())
    assert total < 300_000


def test_bundled_sample_cameras_agree_with_the_pictures():
    """Floor pixels of one view, lifted onto the floor plane (z = 0) with the stored camera and
    projected into the next view, land on the same colours; a 0.2 m error would not."""
    samples = Path(io_images.__file__).resolve().parent.parent / "assets" / "samples" / "scene"
    if not samples.is_dir():
        pytest.skip("sample images not generated yet (tools/make_sample_images.py)")
    transforms = json.loads((samples / "transforms.json").read_text())
    width, height = transforms["w"], transforms["h"]
    k = np.array([[transforms["fl_x"], 0, transforms["cx"]], [0, transforms["fl_y"], transforms["cy"]], [0, 0, 1]])
    opengl_to_opencv = np.diag([1.0, -1.0, -1.0, 1.0])
    cameras = [np.array(f["transform_matrix"]) @ opengl_to_opencv for f in transforms["frames"]]
    pictures = [load_image(samples / f["file_path"]).astype(np.float64) for f in transforms["frames"]]

    ys, xs = (np.mgrid[190:height, 0:width] + 0.5).reshape(2, -1)  # bottom rows: floor only
    for a in range(len(cameras) - 1):
        b = a + 1
        rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(k).T @ cameras[a][:3, :3].T
        origin = cameras[a][:3, 3]
        floor = origin + (-origin[2] / rays[:, 2])[:, None] * rays
        differences = []
        for error in (0.0, 0.2):
            w2c = np.linalg.inv(cameras[b])
            uvw = (floor + [error, 0, 0]) @ w2c[:3, :3].T @ k.T + w2c[:3, 3] @ k.T
            uv = uvw[:, :2] / uvw[:, 2:]
            seen = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 170) & (uv[:, 1] < height)
            assert seen.sum() > 2000
            there = pictures[b][uv[seen, 1].astype(int), uv[seen, 0].astype(int)]
            here = pictures[a][ys[seen].astype(int), xs[seen].astype(int)]
            differences.append(np.abs(there - here).mean())
        assert differences[0] < 8.0 and differences[0] < 0.6 * differences[1], (a, differences)
