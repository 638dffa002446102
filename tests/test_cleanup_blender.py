"""The Clean Up operators in real Blender, on every tested release and every kind of splat
object: the add-on's geometry-nodes mesh, its native point cloud and Blender 5.3's own PLY
import. tests/cleanup_session.py drives them in the release's own bpy; here the results
and exported files are checked with the backend's reader, filters and rasterizer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from addon_release_session import moved_camera
from conftest import BLENDER_VERSIONS, blender_python
from scenario_log import release_scenario, run_session
from splat_render import arrays_of, look_at_origin, psnr, render, write_source_splats

SESSION = Path(__file__).with_name("cleanup_session.py")
STYLES = ("GEOMETRY_NODES", "NATIVE", "BLENDER")


@pytest.fixture(scope="module", params=BLENDER_VERSIONS)
def release(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(f"cleanup_{request.param}")
    write_source_splats(out / "source.ply", np.random.default_rng(11))
    return run_session(blender_python(request.param), SESSION, out, request.param, timeout=600)


def _scenario(release, name, style):
    """The record of cleanup_session.py's scenario ``name`` on ``style`` (skipped where the release lacks it)."""
    __tracebackhide__ = True  # a failure points at the test's line, then the session's
    if style != "GEOMETRY_NODES" and tuple(map(int, release["_version"].split(".")[:2])) < (5, 3):
        pytest.skip(f"Blender {release['_version']} has no native splats")
    return release_scenario(release, f"{name}_{style}")


def _read(path):
    from yonosplat.io.formats import read_splats

    return read_splats(path)


@pytest.mark.parametrize("style", STYLES)
def test_apply_transform_then_export_renders_through_the_moved_camera(release, style):
    r = _scenario(release, "apply_transform", style)
    assert r["result"] == ["FINISHED"] and r["identity"]
    assert r["modifiers"] == (["NODES"] if style == "GEOMETRY_NODES" else [])
    assert r["data_type"] == (None if style == "GEOMETRY_NODES" else "GAUSSIAN_SPLAT")
    out = release["_out"]
    source = arrays_of(_read(out / "source.ply"))
    c2w, K = look_at_origin()
    moved_c2w = moved_camera(c2w)
    original = render(source, c2w, K)
    assert original.mean() > 0.05
    applied = arrays_of(_read(out / f"applied_{style}.ply"))
    through_moved_camera = psnr(render(applied, moved_c2w, K), original)
    # The SH bands had to turn with the splats: without that the colours are wrong (the test can fail).
    unturned = dict(applied, sh=np.concatenate([applied["sh"][:, :1], source["sh"][:, 1:]], axis=1))
    without_sh_turn = psnr(render(unturned, moved_c2w, K), original)
    print(f"Blender {release['_version']} {style}: Apply Transform then Export, through the moved camera "
          f"{through_moved_camera:.1f} dB (SH bands left unturned: {without_sh_turn:.1f} dB)")
    assert through_moved_camera >= 40.0
    assert without_sh_turn < 35.0


def _expected_inside_box(points, box_matrix):
    local = (np.linalg.inv(np.asarray(box_matrix)) @ np.c_[points, np.ones(len(points))].T).T[:, :3]
    return (np.abs(local) <= 1.0).all(axis=1)  # an empty's display size is 1


@pytest.mark.parametrize("style", STYLES)
def test_filters_remove_what_the_backend_filters_say_and_keep_everything_else(release, style):
    r = _scenario(release, "filters", style)
    source = _read(release["_out"] / "source.ply")
    faint = source.opacities < 0.5
    # the preview marks exactly the splats the filter then removes, and removes none itself
    assert r["preview_count"] == 400 and r["preview_marked"] == np.flatnonzero(faint).tolist()
    assert r["opacity_kept"] == np.flatnonzero(~faint).tolist()  # the custom attribute followed its points
    assert not r["preview_attribute_left"]
    exported = arrays_of(_read(release["_out"] / f"opacity_{style}.ply"))
    for key, values in arrays_of(source[~faint]).items():
        np.testing.assert_allclose(exported[key], values, atol=2e-6, err_msg=key)
    assert r["before"] == r["after"] == r["final"]  # modifier, material and native type kept
    kept = np.array(r["opacity_kept"])
    in_box = kept[_expected_inside_box(source.means[kept], r["box_matrix"])]
    assert r["box_kept"] == in_box.tolist() and 0 < len(in_box) < len(kept)
    centre, radius = np.asarray(r["sphere_matrix"])[:3, 3], 0.6
    outside = in_box[np.linalg.norm(source.means[in_box] - centre, axis=1) >= radius]
    assert r["sphere_kept"] == outside.tolist() and 0 < len(outside) < len(in_box)  # Remove Inside
    assert r["size_count"] == len(outside) - round(len(outside) * 0.1) and r["decimate_count"] == 50
    final = _read(release["_out"] / f"final_{style}.ply")
    assert final.num_gaussians == r["final_count"] and final.sh_degree == 1


def test_apply_transform_refuses_an_attribute_on_the_wrong_domain_before_moving_anything(release):
    r = _scenario(release, "apply_transform_refused", "GEOMETRY_NODES")
    assert "has no 'sh_rest_14' attribute of 3 number(s) per point" in r["message"], r["message"]
    assert len(r["message"].strip().splitlines()) == 1 and r["positions_kept"] and r["matrix_kept"]


@pytest.mark.parametrize("style", STYLES)
def test_a_removal_that_fails_half_way_puts_every_point_back(release, style):
    r = _scenario(release, "failed_removal", style)
    assert r["error"]  # it did fail, after emptying the object
    source = _read(release["_out"] / "source.ply")
    assert r["confidence"] == list(range(source.num_gaussians)) and r["before"] == r["after"]
    restored = arrays_of(_read(release["_out"] / f"failed_{style}.ply"))
    for key, values in arrays_of(source).items():
        np.testing.assert_allclose(restored[key], values, atol=2e-6, err_msg=key)


@pytest.mark.parametrize("style", STYLES)
def test_remove_floaters_from_the_ui_finds_them_on_a_thread_and_esc_changes_nothing(release, style):
    from cleanup_session import BACKGROUND_FLOATERS

    from yonosplat.edit import floaters_mask

    r = _scenario(release, "background", style)
    assert r["started"] == ["RUNNING_MODAL"] and r["thread"] == "yonosplat-filter"
    assert r["esc_elsewhere"] == r["key_passes"] == ["PASS_THROUGH"]  # Esc over another editor is not for it
    assert r["finished"] == ["FINISHED"]
    expected = np.flatnonzero(floaters_mask(_read(release["_out"] / "source.ply"), **BACKGROUND_FLOATERS))
    assert r["modal_kept"] == expected.tolist() and 0 < len(expected) < 400  # what the backend's filter keeps
    assert r["esc_here"] == ["CANCELLED"] and r["esc_here_left"]
    # moved, or its values edited, meanwhile: nothing removed
    assert r["moved"] == r["edited"] == ["CANCELLED"] and r["moved_left"] and r["edited_left"]


@pytest.mark.parametrize("style", STYLES)
def test_bad_input_is_one_line_and_leaves_the_object_as_it_was(release, style):
    r = _scenario(release, "filters", style)
    assert "has zero volume" in r["zero_volume"] and repr(r["sphere_name"]) in r["zero_volume"]
    assert "would remove all" in r["remove_all"] and "nothing was changed" in r["remove_all"]
    assert "SH degree 2 is not available" in r["sh_too_high"] and "has SH degree 1" in r["sh_too_high"]
    assert r["unchanged_after_errors"]
    assert "is not a Gaussian splat object: make a YoNoSplat or Blender splat object active" in r["not_splats"]
    for message in ("zero_volume", "remove_all", "sh_too_high"):
        assert len(r[message].strip().splitlines()) == 1, r[message]
