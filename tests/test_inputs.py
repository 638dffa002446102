"""yonosplat.model.inputs: the network's input crops and the K mapping both ways."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from yonosplat.errors import InputError
from yonosplat.model.inputs import crop_transform, prepare_views


def project(k: np.ndarray, points: np.ndarray) -> np.ndarray:
    uvw = points @ k.T
    return uvw[:, :2] / uvw[:, 2:]


def marker_image(width: int, height: int, centres: np.ndarray, radius: float) -> np.ndarray:
    """Black image with an anti-aliased white disc at each centre (continuous pixel coordinates).

    Each pixel's value is the disc's coverage, from 8x8 sub-samples, so even a disc of a
    pixel or two keeps its centroid exactly at its centre."""
    sub = (np.arange(8) + 0.5) / 8
    image = np.zeros((height, width), np.float64)
    for cx, cy in centres:
        x0, x1 = max(int(cx - radius) - 1, 0), min(int(cx + radius) + 2, width)
        y0, y1 = max(int(cy - radius) - 1, 0), min(int(cy + radius) + 2, height)
        ys = (np.arange(y0, y1)[:, None] + sub[None, :]).reshape(-1)
        xs = (np.arange(x0, x1)[:, None] + sub[None, :]).reshape(-1)
        inside = ((xs[None, :] - cx) ** 2 + (ys[:, None] - cy) ** 2) <= radius**2
        coverage = inside.reshape(y1 - y0, 8, x1 - x0, 8).mean(axis=(1, 3))
        image[y0:y1, x0:x1] = np.maximum(image[y0:y1, x0:x1], coverage)
    return np.repeat(np.round(image * 255).astype(np.uint8)[..., None], 3, axis=2)


def blob_centroid(gray: np.ndarray, near_xy: np.ndarray, window: int) -> np.ndarray:
    x0, y0 = int(near_xy[0]) - window, int(near_xy[1]) - window
    patch = gray[max(y0, 0) : y0 + 2 * window, max(x0, 0) : x0 + 2 * window].astype(np.float64)
    ys, xs = np.mgrid[0 : patch.shape[0], 0 : patch.shape[1]] + 0.5
    return np.array([(xs * patch).sum() / patch.sum() + max(x0, 0), (ys * patch).sum() / patch.sum() + max(y0, 0)])


@pytest.mark.parametrize(
    "width,height,target",
    [(640, 480, (224, 224)), (300, 500, (224, 224)), (120, 90, (224, 224)), (800, 300, (518, 280))],
)
def test_k_mapping_keeps_projected_points_on_the_same_content(width, height, target):
    """3D points projected through the original K hit markers drawn there; projected through
    the model K they must hit the same markers in the resized, cropped network input."""
    k = np.array([[0.9 * width, 0.0, 0.52 * width], [0.0, 0.95 * width, 0.47 * height], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(width)
    # Points in front of the camera that land inside the central region that survives the crop.
    model_w, model_h = target
    visible, chosen_xy = [], []
    crop, _ = crop_transform(width, height, model_w, model_h)
    while len(visible) < 6:
        point = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3), rng.uniform(1.5, 3.0)])
        model_xy = crop.to_model(project(k, point[None]))[0]
        inside = 12 < model_xy[0] < model_w - 12 and 12 < model_xy[1] < model_h - 12
        apart = all(np.linalg.norm(model_xy - xy) > 24 for xy in chosen_xy)  # one marker per window
        if inside and apart:
            visible.append(point)
            chosen_xy.append(model_xy)
    points = np.array(visible)
    original_xy = project(k, points)
    radius = 4.0 / min(crop.scale_x, crop.scale_y)  # about 4 px in the network input
    image = marker_image(width, height, original_xy, radius)

    views = prepare_views([image], size=target, intrinsics=[k])
    assert views.pixels.shape == (1, 3, model_h, model_w) and views.pixels.dtype == np.float32
    assert 0.0 <= views.pixels.min() and views.pixels.max() <= 1.0
    np.testing.assert_array_equal(views.image_sizes, [[width, height]])

    model_xy = project(views.model_intrinsics[0], points)
    gray = views.pixels[0, 0]
    for xy in model_xy:
        assert gray[int(xy[1]), int(xy[0])] > 0.5, "projected point misses its marker"
        np.testing.assert_allclose(blob_centroid(gray, xy, window=8), xy, atol=0.35)
    # Mapping back: the model K returns to the original K, the model points to the originals.
    np.testing.assert_allclose(views.k_to_original(views.model_intrinsics[0], 0), k, atol=1e-9)
    np.testing.assert_allclose(views.crops[0].to_original(model_xy), original_xy, atol=1e-9)


def test_crop_numbers_for_a_landscape_image():
    crop, resized = crop_transform(640, 480, 224, 224)
    # Cover 224x224: scale 224/480, width 640*224/480 = 298.67 -> 299, crop 37 px from the left.
    assert resized == (299, 224)
    assert crop.scale_x == pytest.approx(299 / 640) and crop.scale_y == pytest.approx(224 / 480)
    assert (crop.offset_x, crop.offset_y) == (-37.0, 0.0)
    # A principal point at the image centre stays (almost) at the crop centre.
    k = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    k_model = crop.k_to_model(k)
    assert k_model[0, 2] == pytest.approx(112.0, abs=0.5) and k_model[1, 2] == pytest.approx(112.0)
    assert k_model[1, 1] == pytest.approx(500 * 224 / 480)


def test_views_of_different_sizes_map_intrinsics_independently():
    small = np.zeros((240, 320, 3), np.uint8)
    tall = np.zeros((600, 400, 3), np.uint8)
    k_small = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    k_tall = np.array([[350.0, 0, 200], [0, 350, 300], [0, 0, 1]])
    views = prepare_views([small, tall], size=(224, 224), intrinsics=[k_small, k_tall])
    # 320x240 covers 224x224 when resized to 299x224 (whole pixels), so x scales by 299/320.
    np.testing.assert_allclose(views.model_intrinsics[0][[0, 1], [0, 1]], [300 * 299 / 320, 300 * 224 / 240])
    np.testing.assert_allclose(views.model_intrinsics[1][[0, 1], [0, 1]], [350 * 224 / 400, 350 * 224 / 400])
    np.testing.assert_allclose(views.model_intrinsics[:, :2, 2], [[112, 112], [112, 112]], atol=0.5)
    normalised = views.normalized_model_intrinsics()
    np.testing.assert_allclose(normalised[1][0, 0], 350 * 224 / 400 / 224)
    assert views.model_intrinsics is not None and prepare_views([small]).model_intrinsics is None


def test_resize_preserves_content_when_shrinking_and_enlarging():
    rng = np.random.default_rng(3)
    base = cv2.resize(rng.integers(0, 255, (8, 8, 3), dtype=np.uint8), (448, 448), interpolation=cv2.INTER_NEAREST)
    shrunk = prepare_views([base], size=(224, 224)).crops_uint8[0]
    expected = cv2.resize(base, (224, 224), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(shrunk, expected)
    small = cv2.resize(base, (112, 112), interpolation=cv2.INTER_AREA)
    enlarged = prepare_views([small], size=(224, 224)).crops_uint8[0]
    # Blocks of 28x28 px in the enlarged image keep the block colours away from their edges.
    np.testing.assert_allclose(enlarged[14::28, 14::28].astype(int), small[7::14, 7::14].astype(int), atol=3)


@pytest.mark.parametrize(
    "bad_k,message",
    [
        (np.full((3, 3), np.nan), "NaN"),
        (np.array([[-100.0, 0, 10], [0, 100, 10], [0, 0, 1]]), "focal"),
        (np.eye(2), "shape"),
        (np.array([[100.0, 0, 10], [0, 100, 10], [0, 1, 1]]), "last row"),
    ],
)
def test_bad_intrinsics_name_the_view(bad_k, message):
    image = np.zeros((30, 40, 3), np.uint8)
    good_k = np.array([[50.0, 0, 20], [0, 50, 15], [0, 0, 1]])
    with pytest.raises(InputError, match=message) as caught:
        prepare_views([image, image], size=(16, 16), intrinsics=[good_k, bad_k], names=["a.png", "b.png"])
    assert "b.png" in str(caught.value)
    with pytest.raises(InputError, match="2 images"):
        prepare_views([image, image], size=(16, 16), intrinsics=[good_k])


def test_in_memory_arrays_are_validated():
    gray16 = np.full((10, 10), 65535, np.uint16)
    views = prepare_views([gray16], size=(10, 10))
    np.testing.assert_allclose(views.pixels, 1.0)
    with pytest.raises(InputError, match="view 0"):
        prepare_views([np.zeros((10, 10, 5), np.uint8)], size=(8, 8))
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        prepare_views([np.full((10, 10, 3), 2.0)], size=(8, 8))
