"""The installed extension on every tested Blender release (tests/conftest.py's BLENDER_VERSIONS).

For each release one subprocess of tests/addon_release_session.py runs in that release's
own bpy-only Python and drives the add-on as a user would: install the zip, Reconstruct
through the worker backend of this .venv, Import PLY, Export PLY, and a camera round
trip. Here, on the pytest side, the exported files are checked with the backend's own
reader and rasterizer.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from addon_release_session import moved_camera, placement_matrix
from conftest import BLENDER_VERSIONS, blender_python
from scenario_log import release_scenario, run_session
from splat_render import look_at_origin, psnr, render, write_source_splats, write_tiny_images

SESSION = Path(__file__).with_name("addon_release_session.py")


def _write_inputs(folder: Path) -> None:
    rng = np.random.default_rng(11)
    write_tiny_images(folder, rng)
    write_source_splats(folder / "source.ply", rng)


@pytest.fixture(scope="module", params=BLENDER_VERSIONS)
def release(request, tmp_path_factory, extension_zip):
    version = request.param
    out = tmp_path_factory.mktemp(f"blender_{version}")
    _write_inputs(out)
    return run_session(blender_python(version), SESSION, out, version, 900, extension_zip, sys.executable)


scenario = release_scenario


def _native(results) -> bool:
    return scenario(results, "install")["native_available"]


def test_install_enables_the_extension_without_torch(release):
    r = scenario(release, "install")
    assert r["result"] == ["FINISHED"] and r["enabled"] and r["operators"]
    assert r["torch_imported"] is False
    assert r["native_available"] == (tuple(map(int, release["_version"].split(".")[:2])) >= (5, 3))


@pytest.mark.parametrize("style", ["auto", "geometry_nodes"])
def test_reconstruct_through_the_worker(release, style):
    r = scenario(release, f"reconstruct_{style}")
    splat_type = "POINTCLOUD" if style == "auto" and _native(release) else "MESH"
    assert r["result"] == ["FINISHED"]
    assert r["kinds"] == sorted(["CAMERA", "CAMERA", splat_type])
    assert r["cameras"] == ["view_0.png", "view_1.png"]
    assert r["gaussians"] > 0


def test_reconstruct_failure_names_the_image_and_changes_nothing(release):
    r = scenario(release, "reconstruct_broken_image_changes_nothing")
    assert r["message"] and "view_9.png" in r["message"]
    assert r["unchanged"]


def _read(path):
    from yonosplat.io.formats import read_splats

    cloud = read_splats(path)
    return {k: np.asarray(getattr(cloud, k), dtype=np.float64) for k in ("means", "scales", "rotations", "opacities", "sh")}


def test_import_then_export_reproduces_the_file(release):
    r = scenario(release, "import_export")
    out = release["_out"]
    assert r["type_GEOMETRY_NODES"] == "MESH"
    assert r["type_AUTO"] == ("POINTCLOUD" if _native(release) else "MESH")
    source = _read(out / "source.ply")
    for style in ("GEOMETRY_NODES", "AUTO"):
        exported = _read(out / f"identity_{style}.ply")
        for key in source:
            np.testing.assert_allclose(exported[key], source[key], atol=2e-6, err_msg=f"{style} {key}")


@pytest.mark.parametrize("exported", ["placed_GEOMETRY_NODES", "placed_AUTO", "blender_placed"])
def test_moved_object_exports_what_the_moved_camera_sees(release, exported):
    """Rotated, moved and scaled in Blender, the export renders through the same moved camera
    like the original through the original camera: positions, rotations, scales and SH bands moved."""
    if exported == "blender_placed":
        scenario(release, "native_matches_blender_importer")
        if not _native(release):
            pytest.skip(f"Blender {release['_version']} has no importer of its own for splats")
    else:
        scenario(release, "import_export")
    out = release["_out"]
    source = _read(out / "source.ply")
    c2w, K = look_at_origin()
    moved_c2w = moved_camera(c2w)
    original = render(source, c2w, K)
    assert original.mean() > 0.05
    moved = render(_read(out / f"{exported}.ply"), moved_c2w, K)
    assert psnr(moved, original) >= 40.0
    # Without the SH turn the view-dependent colour would be wrong: the test can fail.
    unturned = _read(out / f"{exported}.ply")
    unturned["sh"][:, 1:] = source["sh"][:, 1:]
    assert psnr(render(unturned, moved_c2w, K), original) < 35.0


def test_native_object_has_blenders_importer_attributes(release):
    r = scenario(release, "native_matches_blender_importer")
    if not _native(release):
        pytest.skip(f"Blender {release['_version']} has no native splats")
    assert r["their_type"] == r["our_type"] == "GAUSSIAN_SPLAT"
    assert r["ours"] == r["theirs"]  # the same names, types and order
    assert set(r["differences"]) == {name for name, _ in r["theirs"]}
    assert max(r["differences"].values()) <= 1e-6, r["differences"]


def test_export_of_blenders_own_splat_object_reproduces_its_file(release):
    scenario(release, "native_matches_blender_importer")
    if not _native(release):
        pytest.skip(f"Blender {release['_version']} has no importer of its own for splats")
    source, exported = _read(release["_out"] / "source.ply"), _read(release["_out"] / "blender_identity.ply")
    for key in source:
        np.testing.assert_allclose(exported[key], source[key], atol=2e-6, err_msg=key)


def test_native_style_without_native_splats_is_a_clear_error(release):
    r = scenario(release, "native_style_before_5_3_is_a_clear_error")
    if _native(release):
        assert r["skipped"]
        return
    assert r["message"] and f"Blender {release['_version']}" in r["message"] and "Geometry Nodes" in r["message"]
    assert r["unchanged"]


def test_cameras_round_trip_through_both_formats(release):
    r = scenario(release, "cameras_round_trip")
    for fmt in ("nerfstudio", "colmap"):
        assert r[fmt]["count"] == 3
        assert r[fmt]["max_error"] < 1e-4, r


def test_disable_unregisters_and_stops_running_jobs(release):
    r = scenario(release, "disable")
    assert r["operators_left"] is False
    assert r["pip_ended"] and r["pip_error"] == "Cancelled" and r["pip_exit"] is not None, r


def test_every_format_imports_and_exports_through_the_addon(release):
    r = scenario(release, "formats")
    splat_type = "POINTCLOUD" if _native(release) else "MESH"
    for key in ("spz", "compressed_ply", "splat"):
        assert r[key]["type"] == splat_type and r[key]["size"] > 0, (key, r[key])
    # Our own readers of what the add-on wrote: within each format's quantisation of the source.
    source = _read(release["_out"] / "source.ply")
    spz = _read(release["_out"] / "exported.spz")
    assert np.abs(spz["means"] - source["means"]).max() <= 0.5 / 4096 + 1e-6
    assert np.abs(spz["opacities"] - source["opacities"]).max() <= 0.5 / 255 + 1e-6


def _covariances(arrays):
    from yonosplat.core.geometry import quat_to_matrix

    axes = quat_to_matrix(arrays["rotations"]) * np.asarray(arrays["scales"], dtype=np.float64)[:, None, :]
    return axes @ np.swapaxes(axes, 1, 2)


def test_blenders_spz_importer_reads_our_spz_as_its_ply_importer_reads_the_source(release):
    """Blender 5.3 turns SPZ's right-up-back axes into its own Z-up: (x, y, z) of the file
    become (x, -z, y). Our SPZ holds the PLY's right-down-forward data in right-up-back
    axes, so Blender's SPZ object is its PLY object turned by (x, y, z) -> (x, z, -y)."""
    scenario(release, "formats")
    if not _native(release):
        pytest.skip(f"Blender {release['_version']} has no SPZ importer")
    from yonosplat.core import GaussianScene

    def transform_gaussians(arrays, matrix):
        return GaussianScene(**arrays).transformed(matrix).arrays()

    spz = dict(np.load(release["_out"] / "blender_spz.npz"))
    ply = dict(np.load(release["_out"] / "blender_ply.npz"))
    assert sorted(spz) == sorted(ply)  # the same attributes, SH bands included

    def arrays(attributes):
        bands = [attributes["radiance:base"][:, :3]] + [attributes[f"radiance:sh_{k}"] for k in range(15)]
        return {"means": attributes["position"], "scales": attributes["scale"], "rotations": attributes["rotation"],
                "opacities": attributes["radiance:base"][:, 3], "sh": np.stack(bands, axis=1)}

    turn = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])
    got = arrays(spz)
    # Blender decodes our file to the very numbers our reader decodes (so axes, rotations
    # and every SH sign agree) ...
    decoded = transform_gaussians(_read(release["_out"] / "exported.spz"), turn)
    for key in ("means", "scales", "opacities", "sh"):
        np.testing.assert_allclose(got[key], decoded[key], atol=2e-5, err_msg=key)
    np.testing.assert_allclose(_covariances(got), _covariances(decoded), atol=1e-7)  # quaternion signs may differ
    # Our export of Blender's SPZ object writes what Blender holds, in world space.
    exported = _read(release["_out"] / "blender_spz_exported.ply")
    for key in ("means", "scales", "opacities", "sh"):
        np.testing.assert_allclose(exported[key], decoded[key], atol=2e-5, err_msg=f"export of Blender's SPZ: {key}")
    np.testing.assert_allclose(_covariances(exported), _covariances(decoded), atol=1e-7)
    # ... which, turned back into the PLY's frame, lie within SPZ's quantisation of what its
    # PLY importer makes of the source.
    back = transform_gaussians(got, np.linalg.inv(turn))
    source = arrays(ply)
    assert np.abs(back["means"] - source["means"]).max() <= 0.5 / 4096 + 1e-6
    assert np.abs(np.log(back["scales"] / source["scales"])).max() <= 1 / 32 + 1e-6
    assert np.abs(back["opacities"] - source["opacities"]).max() <= 0.5 / 255 + 1e-6
    assert np.abs(back["sh"][:, 0] - source["sh"][:, 0]).max() <= 0.5 / 255 / 0.15 + 1e-5
    representable = np.abs(source["sh"][:, 1:]) < 0.99  # SPZ's SH bytes span [-1, 127/128]
    assert np.abs(back["sh"][:, 1:] - source["sh"][:, 1:])[representable].max() <= 8.5 / 128 + 1e-5
    scale = np.abs(_covariances(source)).max()
    assert np.abs(_covariances(back) - _covariances(source)).max() < 0.07 * scale  # 1/16 log-scale steps


def test_sog_and_gltf_export_world_space_in_every_splat_style(release, tmp_path):
    """The moved object, exported through the add-on as SOG and glTF in each splat style,
    renders through the moved camera like the source through the original camera (glTF is
    lossless; SOG as well as the backend's SOG of the moved source, within 0.5 dB); each
    file imports again as a splat object. SOG needs Pillow: without it, one line says so and
    nothing is written."""
    from yonosplat.core import GaussianScene
    from yonosplat.io.formats import write_splats

    r = scenario(release, "web_formats")
    out = release["_out"]
    source = _read(out / "source.ply")
    c2w, K = look_at_origin()
    placement = placement_matrix()
    moved_c2w = moved_camera(c2w)
    original = render(source, c2w, K)
    # The backend's own SOG of the moved source: what the add-on's export should match.
    write_splats(tmp_path / "moved.sog", GaussianScene(**source).transformed(placement))
    floors = {"sog": psnr(render(_read(tmp_path / "moved.sog"), moved_c2w, K), original) - 0.5, "gltf": 60.0}
    styles = ("GEOMETRY_NODES", "NATIVE") if _native(release) else ("GEOMETRY_NODES",)
    for style in styles:
        for key, extension in (("sog", ".sog"), ("gltf", ".glb")):
            entry = r[f"{key}_{style}"]
            if key == "sog" and not r["pillow"]:
                assert "Pillow" in entry["message"] and not entry["written"], entry
                continue
            assert entry["message"] is None and entry["type"] == ("POINTCLOUD" if style == "NATIVE" else "MESH"), entry
            moved = render(_read(out / f"web_{style}{extension}"), moved_c2w, K)
            assert psnr(moved, original) >= floors[key], (style, key, psnr(moved, original), floors[key])
