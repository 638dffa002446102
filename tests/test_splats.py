"""The Gaussian splat object in real Blender (bpy module), on every tested release.

Each Blender scenario (tests/splat_scenarios.py) runs in a fresh subprocess of one
release's Python (a clean bpy state, no interference with other test modules), writes
what it measured to a folder, and the assertions run here in pytest against
independent numpy math.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import BLENDER_VERSIONS, blender_python
from splat_scenarios import HEIGHT, REPO, WIDTH, degenerate_gaussians, random_gaussians
from splat_scenarios import scenario_fidelity  # noqa: F401 - benchmarks/bench_addon.py runs it through here

SCENARIO_FILE = Path(__file__).with_name("splat_scenarios.py")
SH_C0 = 0.28209479177387814


# --------------------------------------------------------------------------------------
# Shared synthetic data and an independent brute-force 3DGS reference (numpy).

def quat_to_matrix(q):
    """wxyz -> rotation matrix, through scipy (xyzw), independent of the add-on's own code."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(np.asarray(q, dtype=np.float64)[:, [1, 2, 3, 0]]).as_matrix()


def covariances(scales, rotations):
    axes = quat_to_matrix(rotations) * np.asarray(scales, dtype=np.float64)[:, None, :]
    return axes @ np.swapaxes(axes, 1, 2)


def reference_render(means, covs, opacities, colours, w2c, K, width, height, dilation=0.3):
    """Per pixel centre, every Gaussian front to back: alpha = min(0.99, o exp(-q/2)), skipped below 1/255."""
    cam = means @ w2c[:3, :3].T + w2c[:3, 3]
    keep = cam[:, 2] > 0.01
    cam, covs, opacities, colours = cam[keep], covs[keep], opacities[keep], colours[keep]
    order = np.argsort(cam[:, 2])
    cam, covs, opacities, colours = cam[order], covs[order], opacities[order], colours[order]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    x, y, z = cam.T
    jac = np.zeros((len(cam), 2, 3))
    jac[:, 0, 0], jac[:, 0, 2] = fx / z, -fx * x / z ** 2
    jac[:, 1, 1], jac[:, 1, 2] = fy / z, -fy * y / z ** 2
    rot = w2c[:3, :3]
    cov2d = jac @ rot @ covs @ rot.T @ np.swapaxes(jac, 1, 2) + dilation * np.eye(2)
    conic = np.linalg.inv(cov2d)
    centre = np.stack([fx * x / z + cx, fy * y / z + cy], -1)
    px, py = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    pixels = np.stack([px.ravel(), py.ravel()], -1)
    d = pixels[:, None, :] - centre[None]  # (P, N, 2)
    q = np.einsum("pni,nij,pnj->pn", d, conic, d)
    alpha = np.minimum(0.99, opacities[None] * np.exp(-0.5 * q))
    alpha[alpha < 1 / 255] = 0
    transmittance = np.cumprod(np.concatenate([np.ones((len(pixels), 1)), 1 - alpha[:, :-1]], 1), 1)
    image = (transmittance * alpha) @ colours
    return image.reshape(height, width, 3)


def sh_colours(sh, directions):
    """max(0, SH + 0.5) of (N,K,3) coefficients towards unit directions (N,3), degree <= 3,
    in the 3DGS basis (written from the real SH formulas)."""
    x, y, z = np.asarray(directions, dtype=np.float64).T
    xx, yy, zz = x * x, y * y, z * z
    basis = [np.full_like(x, 0.28209479177387814),
             -0.4886025119029199 * y, 0.4886025119029199 * z, -0.4886025119029199 * x,
             1.0925484305920792 * x * y, -1.0925484305920792 * y * z, 0.31539156525252005 * (2 * zz - xx - yy),
             -1.0925484305920792 * x * z, 0.5462742152960396 * (xx - yy),
             -0.5900435899266435 * y * (3 * xx - yy), 2.890611442640554 * x * y * z,
             -0.4570457994644658 * y * (4 * zz - xx - yy), 0.3731763325901154 * z * (2 * zz - 3 * xx - 3 * yy),
             -0.4570457994644658 * x * (4 * zz - xx - yy), 1.445305721320277 * z * (xx - yy),
             -0.5900435899266435 * x * (xx - 3 * yy)]
    basis = np.stack(basis[: sh.shape[1]], -1)
    return np.clip(np.einsum("nk,nkc->nc", basis, sh) + 0.5, 0, None)


def psnr(a, b):
    mse = np.mean((np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2)
    return float(10 * np.log10(1.0 / mse))


def run_in_blender(name: str, folder: Path, version: str) -> Path:
    """Run scenario ``name`` (see SCENARIOS at the end) in a fresh Python with bpy ``version``."""
    result = subprocess.run([blender_python(version), str(SCENARIO_FILE), name, str(folder)], capture_output=True, text=True,
                            timeout=300, cwd=REPO)
    assert result.returncode == 0, (f"Blender {version} scenario {name} failed:\n{result.stdout[-3000:]}\n"
                                    f"{result.stderr[-3000:]}")
    return folder


# --------------------------------------------------------------------------------------
# Tests.

@pytest.fixture(scope="module", params=BLENDER_VERSIONS)
def round_trip(tmp_path_factory, request):
    return run_in_blender("round_trip", tmp_path_factory.mktemp("round_trip"), request.param)


def _load(folder, name):
    return dict(np.load(folder / f"{name}.npz"))


def test_identity_round_trip_is_exact(round_trip):
    data = random_gaussians(200, seed=1, sh_bands=4)
    out = _load(round_trip, "identity")
    for key, values in data.items():
        np.testing.assert_allclose(out[key], values, atol=1e-5, err_msg=key)


def test_deleted_vertex_stays_deleted(round_trip):
    data = random_gaussians(200, seed=1, sh_bands=4)
    out = _load(round_trip, "deleted")
    keep = np.arange(200) != 5
    assert out["means"].shape == (199, 3)
    for key, values in data.items():
        np.testing.assert_allclose(out[key], values[keep], atol=1e-5, err_msg=key)


def _without_vertex_5(data):
    keep = np.arange(len(data["means"])) != 5
    return {key: values[keep] for key, values in data.items()}


def test_similarity_transform_is_applied_exactly(round_trip):
    data = _without_vertex_5(random_gaussians(200, seed=1, sh_bands=4))  # deleted before
    out = _load(round_trip, "similarity")
    matrix = out["matrix"]
    linear = matrix[:3, :3]
    np.testing.assert_allclose(out["means"], data["means"] @ linear.T + matrix[:3, 3], atol=1e-5)
    factor = np.cbrt(np.linalg.det(linear))
    np.testing.assert_allclose(out["scales"], data["scales"] * factor, atol=1e-5)
    expected_rotations = (linear / factor) @ quat_to_matrix(data["rotations"])
    np.testing.assert_allclose(quat_to_matrix(out["rotations"]), expected_rotations, atol=1e-5)
    np.testing.assert_allclose(out["opacities"], data["opacities"], atol=1e-6)
    # The view-dependent colour turns with the object: towards R d the exported Gaussian
    # shows what the original showed towards d (band 0 is unchanged).
    rotation = linear / factor
    directions = np.random.default_rng(7).normal(size=(len(data["means"]), 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    np.testing.assert_allclose(sh_colours(out["sh"], directions @ rotation.T), sh_colours(data["sh"], directions),
                               atol=1e-5)
    np.testing.assert_allclose(out["sh"][:, 0], data["sh"][:, 0], atol=1e-6)
    assert np.abs(out["sh"][:, 1:] - data["sh"][:, 1:]).max() > 0.01  # the bands really were turned


def test_sheared_transform_moves_covariances(round_trip):
    data = _without_vertex_5(random_gaussians(200, seed=1, sh_bands=4))  # deleted before
    out = _load(round_trip, "sheared")
    linear = out["matrix"][:3, :3]
    expected = linear @ covariances(data["scales"], data["rotations"]) @ linear.T
    got = covariances(out["scales"], out["rotations"])
    np.testing.assert_allclose(got, expected, atol=1e-5 * np.abs(expected).max())
    np.testing.assert_allclose(out["means"], data["means"] @ linear.T + out["matrix"][:3, 3], atol=1e-5)
    assert np.all(np.isclose(np.linalg.norm(out["rotations"], axis=1), 1.0, atol=1e-5))


@pytest.mark.parametrize("case", ["mirrored", "stretched"])
def test_repeated_eigenvalues_and_mirrors_keep_covariances(round_trip, case):
    data = degenerate_gaussians()
    out = _load(round_trip, case)
    linear = out["matrix"][:3, :3]
    expected = linear @ covariances(data["scales"], data["rotations"]) @ linear.T
    got = covariances(out["scales"], out["rotations"])
    np.testing.assert_allclose(got, expected, atol=1e-6)
    assert np.all(out["scales"] >= 0)
    assert np.all(np.isclose(np.linalg.norm(out["rotations"], axis=1), 1.0, atol=1e-5))


@pytest.fixture(scope="module", params=BLENDER_VERSIONS)
def instanced(tmp_path_factory, request):
    return run_in_blender("instances", tmp_path_factory.mktemp("instances"), request.param)


def test_points_are_instanced_not_realised_and_density_thins_the_viewport(instanced):
    counts = json.loads((instanced / "counts.json").read_text())
    visible = 2000 - 7  # seven points sit behind the camera
    assert counts["density_input"] == pytest.approx(0.25)
    assert counts["viewport_full"] == visible
    assert counts["viewport_full_realised_vertices"] == 0
    assert counts["viewport_default_realised_vertices"] == 0
    # A binomial(1993, 0.25) count lies within 5 standard deviations of its mean.
    expected, spread = 0.25 * visible, 5 * np.sqrt(visible * 0.25 * 0.75)
    assert abs(counts["viewport_default"] - expected) < spread, counts
    assert counts["resolution_x_input"] == 320  # driven: 640 px at 50 %
    assert counts["viewport_none"] == 0


def test_renders_draw_every_splat_whatever_the_preview_density(instanced):
    full = _read_png(instanced / "render_preview_False.png")  # density 0, preview only in the viewport
    thinned = _read_png(instanced / "render_preview_True.png")  # density 0 applied to the render too
    assert full.mean() > 0.02
    assert thinned.max() == 0.0


def test_without_camera_splats_span_their_two_largest_axes(instanced):
    """Also checks the per-splat extent: faint splats get smaller octagons."""
    folder = instanced
    data = random_gaussians(2000, seed=2)
    data["means"][:7] = (0.0, 0.0, 9.0)
    transforms = _load(folder, "oriented")["transforms"]
    assert len(transforms) == 2000  # nothing is culled without a camera
    # foreach_get gives each 4x4 column by column; transpose to rows.
    matrices = np.swapaxes(transforms, 1, 2).astype(np.float64)
    # Columns: the Gaussian's axes times sigma times the splat's extent, 3.33 sigma or less
    # where alpha = o exp(-r^2/2) falls below 1/255 sooner.
    extent = np.minimum(3.33, np.sqrt(2 * np.log(255 * data["opacities"].astype(np.float64))))
    axes = quat_to_matrix(data["rotations"]) * (data["scales"] * extent[:, None])[:, None, :]
    for index in range(7, 2000, 97):
        largest_two = np.argsort(data["scales"][index])[1:]
        got = matrices[index, :3, :2]
        np.testing.assert_allclose(matrices[index, :3, 3], data["means"][index], atol=1e-5)
        # The quad's two axes are the two largest Gaussian axes, up to order and sign.
        for column in got.T:
            matches = [min(np.abs(column - axes[index][:, a]).max(), np.abs(column + axes[index][:, a]).max())
                       for a in largest_two]
            assert min(matches) < 1e-5, (index, column, axes[index])


def _fidelity_reference(folder):
    scene = _load(folder, "scene")
    placement = scene["placement"]
    linear = placement[:3, :3]
    means = scene["means"] @ linear.T + placement[:3, 3]
    covs = linear @ covariances(scene["scales"], scene["rotations"]) @ linear.T
    # The SH turn with the object: evaluate them towards the camera in object space.
    camera_in_object = np.linalg.inv(placement) @ scene["camera_to_world"][:, 3]
    directions = scene["means"] - camera_in_object[:3]
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    colours = sh_colours(scene["sh"], directions)
    c2w = scene["camera_to_world"] @ np.diag([1.0, -1.0, -1.0, 1.0])  # Blender camera -> OpenCV axes
    w2c = np.linalg.inv(c2w)
    focal = scene["lens"] * WIDTH / scene["sensor_width"]
    size = max(WIDTH, HEIGHT)
    K = np.array([[focal, 0, WIDTH / 2 - scene["shift"][0] * size],
                  [0, focal, HEIGHT / 2 + scene["shift"][1] * size], [0, 0, 1]])
    return means, covs, scene, colours, w2c, K, directions


def _read_png(path):
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB"), dtype=np.float64) / 255.0


@pytest.fixture(scope="module", params=BLENDER_VERSIONS)
def fidelity(tmp_path_factory, request):
    return run_in_blender("fidelity", tmp_path_factory.mktemp("fidelity"), request.param)


def test_cycles_render_matches_brute_force_splatting(fidelity):
    means, covs, scene, colours, w2c, K, _ = _fidelity_reference(fidelity)
    expected = reference_render(means, covs, scene["opacities"], colours, w2c, K, WIDTH, HEIGHT)
    rendered = _read_png(fidelity / "cycles.png")
    assert rendered.shape == (HEIGHT, WIDTH, 3)
    assert expected.mean() > 0.05  # the splats really are in view
    # The requirement is 30 dB; these settings measure about 58 dB (8-bit rounding), so
    # 40 dB also catches smaller mistakes (a missing dilation, a half-pixel shift).
    assert psnr(rendered, expected) >= 40.0
    # The higher SH bands really shade: the base colour alone would not match.
    base_only = reference_render(means, covs, scene["opacities"], np.clip(SH_C0 * scene["sh"][:, 0] + 0.5, 0, None),
                                 w2c, K, WIDTH, HEIGHT)
    assert psnr(rendered, base_only) < 28.0


def test_cycles_render_matches_backend_rasterizer(fidelity):
    import torch  # .venv has both; a missing one must fail the test, not skip it
    from yonosplat import render
    from yonosplat.core import sh
    means, _, scene, _, w2c, K, directions = _fidelity_reference(fidelity)
    from scipy.spatial.transform import Rotation

    turn = Rotation.from_matrix(scene["placement"][:3, :3]).as_quat()[[3, 0, 1, 2]]
    world_quats = _quat_multiply(turn[None], scene["rotations"].astype(np.float64))

    def tensor(array):
        return torch.as_tensor(np.asarray(array), dtype=torch.float32)

    # The backend's own SH evaluation, towards the camera in object space (the SH turn with the object).
    colours = sh.evaluate_sh(tensor(scene["sh"]), tensor(directions), 3)
    image, _, _ = render.rasterize(tensor(means), tensor(world_quats), tensor(scene["scales"]),
                                   tensor(scene["opacities"]), colours, tensor(w2c[None]), tensor(K[None]),
                                   WIDTH, HEIGHT)
    expected = image[0].numpy().astype(np.float64)
    assert psnr(_read_png(fidelity / "cycles.png"), expected) >= 40.0


def _quat_multiply(a, b):
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


@pytest.mark.parametrize("version", BLENDER_VERSIONS)
def test_bad_input_gets_a_clear_error_and_builds_nothing(tmp_path, version):
    messages = json.loads((run_in_blender("bad_input", tmp_path, version) / "messages.json").read_text())
    assert "splat scales must have shape (4, 3)" in messages["scales_shape"]
    assert "not logits" in messages["opacity_logits"]
    assert "not log scales" in messages["log_scales"]
    assert "(N, K, 3)" in messages["plain_colours"] and "RGB" in messages["plain_colours"]
    assert "NaN" in messages["nan_means"]
    assert "no Gaussians" in messages["empty"]
    assert "'plain mesh' is not a Gaussian splat object" in messages["not_splats"]
    assert messages["unchanged"] is True  # nothing half-built is left behind
