"""yonosplat.core: the scene and camera types and their maths, the same on numpy and torch."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from yonosplat.core import Cameras, GaussianScene
from yonosplat.core import geometry, sh
from yonosplat.core.geometry import build_covariance
from yonosplat.errors import InputError
from yonosplat.render import rasterize, render


def random_quats(count, seed=0):
    return np.random.default_rng(seed).normal(size=(count, 4))


def random_scene(count=300, degree=2, seed=0, spread=1.0) -> GaussianScene:
    rng = np.random.default_rng(seed)
    means = rng.uniform(-spread, spread, (count, 3))
    means[:, 2] += 4.0
    return GaussianScene(means=means.astype(np.float32),
                         scales=rng.uniform(0.02, 0.15, (count, 3)).astype(np.float32),
                         rotations=random_quats(count, seed).astype(np.float32),
                         opacities=rng.uniform(0.3, 1.0, count).astype(np.float32),
                         sh=(rng.normal(size=(count, (degree + 1) ** 2, 3)) * 0.5).astype(np.float32))


def square_cameras(count=2, size=(40, 30)) -> Cameras:
    c2w = np.tile(np.eye(4), (count, 1, 1))
    c2w[:, 0, 3] = np.linspace(-0.3, 0.3, count)
    K = np.tile(np.array([[50.0, 0, size[0] / 2], [0, 50.0, size[1] / 2], [0, 0, 1]]), (count, 1, 1))
    return Cameras(c2w, K, np.tile(size, (count, 1)), [f"cam{i}" for i in range(count)])


@pytest.mark.parametrize("name, make_args", [
    ("quat_to_matrix", lambda: (random_quats(50),)),
    ("matrix_to_quat", lambda: (geometry.quat_to_matrix(random_quats(50)),)),
    ("quat_multiply", lambda: (random_quats(50, 1), random_quats(50, 2))),
    ("build_covariance", lambda: (np.abs(random_quats(50, 3)[:, :3]), random_quats(50, 4))),
    ("invert_rigid", lambda: (square_cameras(3).c2w,)),
    ("max_pairwise_distance", lambda: (square_cameras(3).c2w,)),
    ("opencv_to_opengl", lambda: (square_cameras(3).c2w,)),
])
def test_numpy_and_torch_give_the_same_answer(name, make_args):
    function = getattr(geometry, name)
    args = make_args()
    expected = function(*args)
    got = function(*(torch.from_numpy(np.asarray(a)) for a in args))
    assert isinstance(got, torch.Tensor)
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-12)


def test_rotation_conversions_invert_each_other_even_near_half_turns():
    q = random_quats(2000, 5)
    q[:500, 0] = 1e-4  # near 180 degrees, where the naive formula loses all accuracy
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    np.testing.assert_allclose(geometry.matrix_to_quat(geometry.quat_to_matrix(q)), q, atol=1e-10)
    a, b = random_quats(10, 6), random_quats(10, 7)
    np.testing.assert_allclose(geometry.quat_to_matrix(geometry.quat_multiply(a, b)),
                               geometry.quat_to_matrix(a) @ geometry.quat_to_matrix(b), atol=1e-12)


def test_pose_scale_has_a_finite_gradient():
    c2w = torch.from_numpy(square_cameras(3).c2w).requires_grad_(True)
    geometry.max_pairwise_distance(c2w).backward()
    assert torch.isfinite(c2w.grad).all() and c2w.grad.abs().sum() > 0


def test_gradients_flow_through_the_torch_rotation_maths():
    rot = torch.from_numpy(geometry.quat_to_matrix(random_quats(6, 8))).requires_grad_(True)
    local = torch.from_numpy(random_quats(6, 9)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda r, q: geometry.quat_multiply(geometry.matrix_to_quat(r), q), (rot, local))


def test_covariance_decomposition_and_pose_checks():
    scales, quats = np.exp(np.random.default_rng(2).normal(size=(100, 3))), random_quats(100, 2)
    cov = geometry.build_covariance(scales, quats)
    s2, q2 = geometry.covariance_to_scale_rotation(cov)
    np.testing.assert_allclose(geometry.build_covariance(s2, q2), cov, rtol=1e-9, atol=1e-12)
    s3, q3 = geometry.covariance_to_scale_rotation(torch.from_numpy(cov))
    np.testing.assert_allclose(geometry.build_covariance(s3, q3).numpy(), cov, rtol=1e-9, atol=1e-12)
    s4, q4 = geometry.covariance_to_scale_rotation(torch.from_numpy(cov).float())
    assert s4.dtype == q4.dtype == torch.float32

    poses = square_cameras(3).c2w
    geometry.check_rigid(poses)
    normalised, scale = geometry.normalize_poses(torch.from_numpy(poses))
    np.testing.assert_allclose(normalised.numpy()[0], np.eye(4), atol=1e-12)
    assert float(scale) == pytest.approx(0.6)
    with pytest.raises(InputError, match="not a rigid transform"):
        geometry.check_rigid(poses * 2)
    with pytest.raises(InputError, match="coincident"):
        geometry.normalize_poses(np.tile(np.eye(4), (2, 1, 1)))


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_sh_evaluation_on_numpy_and_torch(degree):
    rng = np.random.default_rng(degree)
    coeffs, dirs = rng.normal(size=(20, 16, 3)), rng.normal(size=(20, 3))
    unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    expected = np.maximum((sh.sh_basis(unit, degree)[..., None] * coeffs[:, :(degree + 1) ** 2]).sum(1) + 0.5, 0)
    np.testing.assert_allclose(sh.evaluate_sh(coeffs, dirs, degree), expected, atol=1e-12)
    got = sh.evaluate_sh(torch.from_numpy(coeffs), torch.from_numpy(dirs), degree)
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-12)


def test_the_core_and_the_file_formats_import_without_torch():
    code = ("import sys; import yonosplat.core, yonosplat.io.formats, yonosplat.io.cameras; "
            "assert 'torch' not in sys.modules, 'torch was imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_scene_indexing_conversions_and_derived_covariances():
    scene = random_scene(100)
    keep = scene.opacities > 0.6
    subset = scene[keep]
    assert subset.num_gaussians == int(keep.sum()) and subset.sh_degree == 2
    np.testing.assert_array_equal(subset.means, scene.means[keep])
    tensors = scene.to_torch()
    assert tensors.means.dtype == torch.float32
    np.testing.assert_allclose(tensors.covariances.numpy(), scene.covariances, rtol=1e-5, atol=1e-9)
    np.testing.assert_array_equal(tensors.to_numpy().sh, scene.sh)
    batched = GaussianScene(**{k: torch.stack([v, v * 0 + v]) for k, v in tensors.arrays().items()})
    assert batched.num_gaussians == 100 and batched[1].means.shape == (100, 3)
    assert batched.covariances.shape == (2, 100, 3, 3)


def _colour_towards(scene: GaussianScene, direction) -> np.ndarray:
    return sh.evaluate_sh(scene.sh.astype(np.float64), np.broadcast_to(direction, scene.means.shape), scene.sh_degree)


@pytest.mark.parametrize("kind", ["similarity", "sheared"])
def test_transformed_moves_positions_shapes_and_view_dependent_colour(kind):
    scene = random_scene(200, degree=3, seed=3)
    rotation = geometry.quat_to_matrix(np.array([0.9, 0.2, -0.3, 0.1]))
    linear = 1.7 * rotation if kind == "similarity" else rotation @ np.array([[1.0, 0.4, 0], [0, 2.0, 0], [0, 0, 0.5]])
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = linear, [0.5, -1.0, 2.0]
    moved = scene.transformed(matrix)
    np.testing.assert_allclose(moved.means, scene.means @ linear.T + matrix[:3, 3], atol=1e-5)
    np.testing.assert_allclose(moved.covariances, linear @ scene.covariances @ linear.T, rtol=1e-4, atol=1e-6)
    # What the moved Gaussians show towards U d is what the originals showed towards d.
    turn = linear / 1.7 if kind == "similarity" else geometry.orthogonal_part(linear)
    d = np.array([0.3, -0.5, 0.8])
    np.testing.assert_allclose(_colour_towards(moved, turn @ d), _colour_towards(scene, d), atol=1e-5)
    np.testing.assert_array_equal(moved.opacities, scene.opacities)
    with pytest.raises(InputError, match="not invertible"):
        scene.transformed(np.diag([1.0, 0.0, 1.0, 1.0]))


def test_cameras_resize_subset_and_axes():
    cameras = square_cameras(3, size=(40, 30))
    half = cameras.resized(20, 15)
    np.testing.assert_allclose(half.K[:, :2], cameras.K[:, :2] / 2)
    np.testing.assert_array_equal(half.K[:, 2], [[0, 0, 1]] * 3)
    assert cameras[1].names == ["cam1"] and len(cameras[[0, 2]]) == 2
    assert (cameras.fit_within(20).sizes == [20, 15]).all()
    same = Cameras.of_size(cameras.c2w, cameras.K, 40, 30)
    np.testing.assert_array_equal(same.sizes, cameras.sizes)
    with pytest.raises(InputError, match="cameras need"):
        Cameras(cameras.c2w, cameras.K[:2], cameras.sizes)


def test_cameras_moved_with_their_scene_see_the_same_picture():
    scene, cameras = random_scene(300), square_cameras(2)
    c, d = np.cos(0.4), np.sin(0.4)
    move = np.eye(4)
    move[:3, :3] = 2.5 * np.array([[c, 0, d], [0, 1, 0], [-d, 0, c]])
    move[:3, 3] = [1.0, -2.0, 0.5]
    moved = cameras.transformed(move)
    assert moved.names == cameras.names and moved.c2w.dtype == cameras.c2w.dtype
    np.testing.assert_array_equal(moved.K, cameras.K)
    geometry.check_rigid(moved.c2w)  # still rigid: the scale went into the positions only
    before = render(scene, cameras).colors
    after = render(scene.transformed(move), moved).colors
    assert float(before.max()) > 0.1 and float((after - before).abs().max()) < 1e-4
    for bad in (np.diag([1.0, 2.0, 1.0, 1.0]), np.diag([-1.0, 1.0, 1.0, 1.0])):  # uneven scale, mirror
        with pytest.raises(InputError, match="scene.transformed"):
            cameras.transformed(bad)


def test_render_is_rasterize_of_the_scene_and_cameras():
    scene, cameras = random_scene(300), square_cameras(2)
    colors, alphas, depths = render(scene, cameras, background=(0.2, 0.3, 0.4))
    t = scene.to_torch()
    expected = rasterize(t.means, t.rotations, t.scales, t.opacities, t.sh,
                         torch.from_numpy(np.linalg.inv(cameras.c2w)).float(), torch.from_numpy(cameras.K).float(),
                         40, 30, sh_degree=2, backgrounds=torch.tensor([[0.2, 0.3, 0.4]] * 2))
    for got, want in zip((colors, alphas, depths), expected):
        torch.testing.assert_close(got, want)
    assert float(alphas.max()) > 0.5  # the scene is in view
    mixed = Cameras.concatenate([cameras[0], cameras[1].resized(20, 15)])
    with pytest.raises(ValueError, match="different image sizes"):
        render(scene, mixed)
    # Covariances a caller keeps (refinement's fixed shapes) draw what the scales and rotations do.
    kept = build_covariance(t.scales, t.rotations)
    for got, want in zip(render(scene, cameras, background=(0.2, 0.3, 0.4), covars=kept), (colors, alphas, depths)):
        torch.testing.assert_close(got, want)
