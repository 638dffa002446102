"""yonosplat.io.ply: the standard 3DGS PLY layout, round trips, foreign files, bad files."""

from __future__ import annotations

import numpy as np
import pytest

from yonosplat.errors import InputError
from yonosplat.core import Cameras, GaussianScene
from yonosplat.io.ply import read_ply, write_ply
from yonosplat.core.geometry import covariance_to_scale_rotation, matrix_to_quat, quat_to_matrix
from yonosplat.reconstruction import Reconstruction


def random_gaussians(n, degree, seed=0):
    rng = np.random.default_rng(seed)
    quats = rng.normal(size=(n, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    quats[quats[:, 0] < 0] *= -1
    return dict(
        means=rng.normal(size=(n, 3)).astype(np.float32),
        scales=np.exp(rng.normal(-3, 1, size=(n, 3))).astype(np.float32),
        rotations=quats.astype(np.float32),
        opacities=rng.uniform(0.01, 0.99, size=n).astype(np.float32),
        sh=rng.normal(size=(n, (degree + 1) ** 2, 3)).astype(np.float32),
    )


def covariances_of(scales, rotations):
    rs = quat_to_matrix(rotations) * scales.astype(np.float64)[:, None, :]
    return rs @ np.swapaxes(rs, -1, -2)


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_round_trip_every_sh_degree(tmp_path, degree):
    g = random_gaussians(500, degree, seed=degree)
    path = write_ply(tmp_path / "a.ply", **g)
    cloud = read_ply(path)
    assert cloud.sh_degree == degree and cloud.num_gaussians == 500
    np.testing.assert_array_equal(cloud.means, g["means"])  # stored as is: bit exact
    np.testing.assert_array_equal(cloud.sh, g["sh"])
    np.testing.assert_allclose(cloud.opacities, g["opacities"], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(cloud.scales, g["scales"], rtol=1e-6)
    np.testing.assert_allclose(cloud.rotations, g["rotations"], atol=1e-7)
    # Writing what was read and reading again changes nothing at all.
    again = read_ply(write_ply(tmp_path / "b.ply", cloud))
    for name in ("means", "scales", "rotations", "opacities", "sh"):
        np.testing.assert_array_equal(getattr(again, name), getattr(cloud, name))
    assert (tmp_path / "a.ply").read_bytes()[: 3] == b"ply"


def test_header_and_sh_layout_match_3dgs(tmp_path):
    g = random_gaussians(3, 3)
    raw = write_ply(tmp_path / "g.ply", **g).read_bytes()
    header = raw[: raw.index(b"end_header")].decode().splitlines()
    props = [line.split()[2] for line in header if line.startswith("property")]
    assert props[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    assert props[9:54] == [f"f_rest_{i}" for i in range(45)]
    assert props[54:] == ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    assert "format binary_little_endian 1.0" in header
    body = np.frombuffer(raw[raw.index(b"end_header\n") + 11:], dtype="<f4").reshape(3, 62)
    # f_rest is channel-major: f_rest_(c*15 + k) is coefficient k+1 of channel c.
    np.testing.assert_array_equal(body[:, 9 + 15 * 2 + 4], g["sh"][:, 5, 2])
    np.testing.assert_allclose(body[:, 54], np.log(g["opacities"] / (1 - g["opacities"])), rtol=1e-5)
    np.testing.assert_allclose(body[:, 55:58], np.log(g["scales"]), rtol=1e-5)
    np.testing.assert_array_equal(body[:, 3:6], 0.0)


def test_reconstruction_round_trips_with_its_derived_covariances(tmp_path):
    g = random_gaussians(200, 1, seed=4)
    n = 200
    rec = Reconstruction(
        scene=GaussianScene(g["means"], g["scales"], g["rotations"], g["opacities"], g["sh"]),
        cameras=Cameras(np.eye(4, dtype=np.float32)[None], np.eye(3, dtype=np.float32)[None],
                        np.array([[8, 8]], np.int32)),
        view_index=np.zeros(n, np.int32), predicted_focal=np.ones((1, 2), np.float32),
        model_intrinsics=np.eye(3, dtype=np.float32)[None], model_size=(8, 8))
    cov = covariances_of(g["scales"], g["rotations"])
    np.testing.assert_allclose(rec.scene.covariances, cov, rtol=1e-5, atol=1e-7 * float(np.abs(cov).max()))
    cloud = read_ply(write_ply(tmp_path / "rec.ply", rec.scene))
    np.testing.assert_allclose(cloud.rotations, rec.scene.rotations, atol=1e-7)
    np.testing.assert_allclose(cloud.scales, rec.scene.scales, rtol=1e-6)
    np.testing.assert_allclose(cloud.covariances, rec.scene.covariances, rtol=1e-4,
                               atol=1e-7 * float(np.abs(cov).max()))


def test_covariances_alone_are_decomposed(tmp_path):
    g = random_gaussians(100, 0, seed=6)
    cov = covariances_of(g["scales"], g["rotations"])
    cloud = read_ply(write_ply(tmp_path / "m.ply", means=g["means"], covariances=cov, opacities=g["opacities"],
                               sh=g["sh"]))
    np.testing.assert_allclose(cloud.covariances, cov, rtol=1e-4, atol=1e-7 * float(np.abs(cov).max()))
    assert np.allclose(np.linalg.det(quat_to_matrix(cloud.rotations)), 1.0, atol=1e-5)


def test_numpy_rotation_helpers_invert_each_other():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(1000, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    np.testing.assert_allclose(matrix_to_quat(quat_to_matrix(q)), q, atol=1e-12)
    s = np.exp(rng.normal(size=(1000, 3)))
    cov = covariances_of(s, q)
    s2, q2 = covariance_to_scale_rotation(cov)
    np.testing.assert_allclose(covariances_of(s2, q2), cov, rtol=1e-9, atol=1e-12)
    assert np.allclose(np.linalg.det(quat_to_matrix(q2)), 1.0)


FOREIGN_HEADER = """ply
format {fmt} 1.0
comment Generated by some other splatting tool
comment another comment
obj_info made elsewhere
element vertex {n}
property float rot_3
property float y
property float x
property float z
property float f_dc_2
property float f_dc_1
property float f_dc_0
{rest}property float opacity
property float scale_2
property float scale_1
property float scale_0
property float rot_0
property float rot_1
property float rot_2
property uchar segment
property double confidence
end_header
"""


def _foreign_file(tmp_path, fmt, degree=3, n=4, seed=7):
    """A file laid out as another tool might: other property order, comments, extras."""
    g = random_gaussians(n, degree, seed)
    k = (degree + 1) ** 2 - 1
    rest_names = [f"f_rest_{i}" for i in range(3 * k)]
    names = ["rot_3", "y", "x", "z", "f_dc_2", "f_dc_1", "f_dc_0", *rest_names, "opacity", "scale_2", "scale_1",
             "scale_0", "rot_0", "rot_1", "rot_2", "segment", "confidence"]
    rest = g["sh"][:, 1:, :].transpose(0, 2, 1).reshape(n, -1)
    values = {"x": g["means"][:, 0], "y": g["means"][:, 1], "z": g["means"][:, 2],
              "opacity": np.log(g["opacities"] / (1 - g["opacities"])), "segment": np.arange(n) + 3,
              "confidence": np.linspace(0, 1, n)}
    for i in range(3):
        values[f"f_dc_{i}"] = g["sh"][:, 0, i]
        values[f"scale_{i}"] = np.log(g["scales"][:, i])
    for i in range(4):
        values[f"rot_{i}"] = g["rotations"][:, i] * 2.0  # unnormalised quaternions are common
    for i, name in enumerate(rest_names):
        values[name] = rest[:, i]
    header = FOREIGN_HEADER.format(fmt=fmt, n=n, rest="".join(f"property float {r}\n" for r in rest_names))
    path = tmp_path / f"foreign_{fmt}.ply"
    if fmt == "ascii":
        rows = [" ".join(repr(float(values[p][i])) if p != "segment" else str(int(values[p][i])) for p in names)
                for i in range(n)]
        path.write_bytes(header.encode() + ("\n".join(rows) + "\n").encode())
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        dtype = [(p, order + ("u1" if p == "segment" else "f8" if p == "confidence" else "f4")) for p in names]
        table = np.empty(n, dtype=dtype)
        for p in names:
            table[p] = values[p]
        path.write_bytes(header.encode() + table.tobytes() + b"\n")  # a stray newline at the end is harmless
    return path, g


@pytest.mark.parametrize("fmt", ["binary_little_endian", "binary_big_endian", "ascii"])
def test_reads_files_from_other_tools(tmp_path, fmt):
    path, g = _foreign_file(tmp_path, fmt)
    cloud = read_ply(path)
    assert cloud.sh_degree == 3
    np.testing.assert_allclose(cloud.means, g["means"], rtol=1e-6)
    np.testing.assert_allclose(cloud.sh, g["sh"], rtol=1e-6)
    np.testing.assert_allclose(cloud.opacities, g["opacities"], rtol=1e-5)
    np.testing.assert_allclose(cloud.scales, g["scales"], rtol=1e-5)
    np.testing.assert_allclose(cloud.rotations, g["rotations"], atol=1e-6)
    assert sorted(cloud.extra) == ["confidence", "segment"]
    np.testing.assert_array_equal(cloud.extra["segment"], np.arange(4) + 3)
    # Extras survive a write/read.
    again = read_ply(write_ply(tmp_path / "copy.ply", cloud))
    np.testing.assert_array_equal(again.extra["segment"], cloud.extra["segment"])
    np.testing.assert_array_equal(again.extra["confidence"], cloud.extra["confidence"])


def test_malformed_files_are_rejected_with_the_file_name(tmp_path):
    good = write_ply(tmp_path / "good.ply", **random_gaussians(10, 1)).read_bytes()
    cases = {
        "truncated.ply": (good[:-50], "truncated"),
        "notply.ply": (b"hello world\n", "not a PLY"),
        "noend.ply": (good[:100], "end_header"),
        "mesh.ply": (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                     b"property float z\nend_header\n0 0 0\n", "missing vertex properties"),
        "badfmt.ply": (b"ply\nformat binary_middle_endian 1.0\nelement vertex 0\nend_header\n", "unsupported PLY format"),
        "badline.ply": (b"ply\nformat ascii 1.0\nelement vertex x\nend_header\n", "malformed"),
    }
    for name, (content, message) in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(InputError, match=message) as info:
            read_ply(tmp_path / name)
        assert name in str(info.value)
    with pytest.raises(InputError, match="no such file"):
        read_ply(tmp_path / "absent.ply")


def test_write_rejects_bad_arrays_and_leaves_no_file(tmp_path):
    g = random_gaussians(5, 0)
    g["means"][2, 1] = np.nan
    with pytest.raises(InputError, match="means contains NaN"):
        write_ply(tmp_path / "bad.ply", **g)
    g = random_gaussians(5, 0)
    with pytest.raises(InputError, match="opacities must be"):
        write_ply(tmp_path / "bad.ply", **dict(g, opacities=g["opacities"][:4]))
    assert list(tmp_path.iterdir()) == []


def test_cloud_is_a_dataclass_with_base_colours(tmp_path):
    g = random_gaussians(5, 0)
    cloud = read_ply(write_ply(tmp_path / "c.ply", **g))
    assert isinstance(cloud, GaussianScene)
    np.testing.assert_allclose(cloud.colors, np.clip(0.28209479177387814 * g["sh"][:, 0] + 0.5, 0, 1), atol=1e-6)


def test_formats_import_without_torch(tmp_path):
    """Blender uses these modules without torch: importing torch here must not happen."""
    import subprocess
    import sys

    code = ("import sys; sys.modules['torch'] = None\n"  # any 'import torch' now raises ImportError
            "from yonosplat.io.ply import read_ply, write_ply\n"
            "from yonosplat.io.cameras import read_transforms, write_camera_files\n"
            "import numpy as np\n"
            f"write_ply({str(tmp_path / 'x.ply')!r}, means=np.zeros((2, 3)), scales=np.ones((2, 3)),"
            " rotations=np.tile([1.0, 0, 0, 0], (2, 1)), opacities=np.full(2, 0.5), sh=np.zeros((2, 1, 3)))\n"
            f"print(read_ply({str(tmp_path / 'x.ply')!r}).num_gaussians)\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "2"
