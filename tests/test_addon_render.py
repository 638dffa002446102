"""The splat object as Blender users render and animate it, on every tested release.

One subprocess of tests/render_session.py per release (conftest.BLENDER_VERSIONS) installs
the extension zip and records: EEVEE renders of both splat styles, a missing engine, the
*Camera Path* operator, Reconstruct's redo from the kept result, the reconstruction job's
states on real threads and the operator's own modal handlers. Here the renders are
compared with the backend rasterizer and the records are checked.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import BLENDER_VERSIONS, blender_python
from render_session import PATH_CAMERAS, PATH_FRAMES_PER_CAMERA, RENDER_SIZE
from scenario_log import release_scenario, run_session
from splat_render import look_at_origin, psnr, render, write_tiny_images

SESSION = Path(__file__).with_name("render_session.py")
FOCAL = 60.0


def _cloud(count: int = 300, seed: int = 5) -> dict:
    """Random Gaussians with view-dependent colour (SH degree 1) around the origin."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(count, 4))
    sh = rng.normal(size=(count, 4, 3)) * 0.25
    sh[:, 0] *= 3.0
    return {"means": rng.uniform(-1, 1, (count, 3)), "scales": rng.uniform(0.02, 0.12, (count, 3)),
            "rotations": q / np.linalg.norm(q, axis=1, keepdims=True), "opacities": rng.uniform(0.1, 0.95, count),
            "sh": sh}


def _write_inputs(folder: Path) -> None:
    write_tiny_images(folder, np.random.default_rng(3))
    np.savez(folder / "cloud.npz", **_cloud())
    c2w, K = look_at_origin(focal=FOCAL, size=RENDER_SIZE)
    np.savez(folder / "camera.npz", c2w=c2w, K=K)


@pytest.fixture(scope="module", params=BLENDER_VERSIONS)
def release(request, tmp_path_factory, extension_zip):
    version = request.param
    out = tmp_path_factory.mktemp(f"render_{version}")
    _write_inputs(out)
    return run_session(blender_python(version), SESSION, out, version, 1200, extension_zip, sys.executable)


scenario = release_scenario


# ---------------------------------------------------------------------- EEVEE

def _eevee_psnr(results, style: str) -> float:
    from PIL import Image

    c2w, K = look_at_origin(focal=FOCAL, size=RENDER_SIZE)
    reference = np.round(np.clip(render(_cloud(), c2w, K, RENDER_SIZE), 0, 1) * 255) / 255
    image = np.asarray(Image.open(results["_out"] / f"eevee_{style}.png").convert("RGB"), dtype=np.float64) / 255
    return psnr(image, reference)


def test_eevee_draws_geometry_node_splats_like_the_rasterizer_in_one_sample(release):
    record = scenario(release, "eevee")
    assert record["GEOMETRY_NODES_operator"] == ["FINISHED"]  # Splat Render Settings, Quick Look
    record = record["GEOMETRY_NODES"]
    assert record["samples"] == 1 and record["view_transform"] == "Raw"
    assert _eevee_psnr(release, "GEOMETRY_NODES") >= 35.0


def test_eevee_draws_native_splats(release):
    record = scenario(release, "eevee")
    if not scenario(release, "install")["native_available"]:
        assert "NATIVE" not in record
        pytest.skip(f"Blender {release['_version']} has no native splats")
    assert record["NATIVE_operator"] == ["FINISHED"]
    assert record["NATIVE"]["view_transform"] == "Standard" and record["NATIVE"]["samples"] == 16
    # Blender's EEVEE draws its own splats larger and brighter than a 3DGS rasterizer, and
    # more samples do not close the gap (this scene: 18.2 dB at 16 samples, 18.5 dB at 64;
    # docs/addon.md#rendering). A black picture scores 10.2 dB, the flipped reference 14.9 dB:
    # the bound still fails a render that lost the splats or their placement.
    assert _eevee_psnr(release, "NATIVE") >= 16.0


def test_render_settings_for_the_final_frame_select_cycles(release):
    record = scenario(release, "eevee")["final"]
    assert record["result"] == ["FINISHED"] and record["engine"] == "CYCLES" and record["samples"] == 4
    native = scenario(release, "install")["native_available"]
    assert record["view_transform"] == ("Standard" if native else "Raw")  # the last object built is native there


def test_an_engine_the_release_lacks_is_one_clear_line_and_changes_nothing(release):
    record = scenario(release, "eevee")
    message = record["missing_engine"]
    assert message and "\n" not in message.strip() and "not available" in message and "'EEVEE'" in message
    assert release["_version"] in message
    assert record["engine_unchanged"]


# ---------------------------------------------------------------------- camera path

@pytest.mark.parametrize("kind", ["cameras", "loop"])
def test_camera_path_is_each_input_camera_at_its_key_frame(release, kind):
    record = scenario(release, "camera_path")[kind]
    assert record["result"] == ["FINISHED"] and record["camera_is_new"]
    count = len(PATH_CAMERAS)
    last = (count - 1) * PATH_FRAMES_PER_CAMERA + 1 if kind == "cameras" else count * PATH_FRAMES_PER_CAMERA
    assert record["frames"] == [1, last] and record["fps"] == 30
    errors = record["key_errors"]
    assert errors["pose"] < 1e-5, errors
    assert errors["lens"] < 1e-6 and errors["shift"] < 1e-6, errors


@pytest.mark.parametrize("kind", ["cameras", "loop"])
def test_camera_path_never_flips(release, kind):
    # Neighbouring input cameras are at most about 135 degrees apart, four frames between
    # them: a flip (the long way round) would turn 180 degrees or more in one frame.
    assert scenario(release, "camera_path")[kind]["largest_turn_deg"] < 60.0


def test_orbit_circles_the_splats_at_one_distance(release):
    record = scenario(release, "camera_path")["orbit"]
    assert record["result"] == ["FINISHED"] and record["frames"] == [1, 12]
    assert record["distance_spread"] < 1e-3 * record["distance"]


def test_camera_path_bad_input_is_one_line_and_changes_nothing(release):
    record = scenario(release, "camera_path_bad_input")
    assert "at least 2 cameras" in record["one_camera"] and "\n" not in record["one_camera"].strip()
    assert record["one_camera_unchanged"]
    assert "no splats" in record["empty_orbit"] and record["empty_orbit_unchanged"]


# ---------------------------------------------------------------------- redo

def test_redo_with_another_splat_style_rebuilds_without_the_network(release):
    record = scenario(release, "redo")
    assert record["first_events"] > 0  # the first run did run the network (through the worker)
    assert record["style_events"] == 0 and record["style_result"] == ["FINISHED"]
    native = scenario(release, "install")["native_available"]
    assert record["style_type"] == ("POINTCLOUD" if native else "MESH")
    assert record["style_gaussians"] == record["full_gaussians"]


def test_redo_prunes_the_kept_result_as_the_backend_would(release):
    record = scenario(release, "redo")
    assert record["prune_events"] == 0
    assert record["pruned_gaussians"] == record["expected_pruned"] < record["full_gaussians"]


def test_an_input_changed_on_disk_runs_the_network_again(release):
    assert scenario(release, "redo")["changed_input_events"] > 0


def test_redo_with_the_recorded_properties_rebuilds_the_kept_result(release):
    record = scenario(release, "redo_from_recorded_properties")
    assert record["first"]["result"] == ["FINISHED"] and record["first"]["events"] > 0
    assert record["recorded_inputs"].endswith("images") and record["kept_result"]
    # The panel's folder changed, yet the redo rebuilt the first run's result without the network.
    assert record["redo_result"] == ["FINISHED"] and record["redo_events"] == 0
    assert record["redo_gaussians"] == record["first"]["gaussians"]


def test_a_redo_whose_result_is_gone_says_so_and_runs_nothing(release):
    record = scenario(release, "redo_from_recorded_properties")
    assert "no longer kept" in record["gone"] and "\n" not in record["gone"].strip()
    assert record["gone_events"] == 0 and record["gone_unchanged"]


def test_the_redo_panel_offers_only_what_rebuilds(release):
    assert scenario(release, "redo")["redo_options"] == ["splat_style", "preview_density", "z_up",
                                                          "prune_threshold"]


# ---------------------------------------------------------------------- the job and the modal handlers

def test_reconstruction_job_states_on_real_threads(release):
    record = scenario(release, "job_states")
    assert record["running_after_start"]
    assert record["second_run"] and "already running" in record["second_run"]
    assert record["stages"], "no progress was seen while the job ran"
    assert record["done"]["error"] == "None" and record["done"]["gaussians"] > 0 and record["done"]["fraction"] == 1.0
    assert record["error"]["finished"] and record["error"]["outcome"] and "view_1.png" in record["error"]["error"]
    assert record["cancel_asked"] and record["cancelled"] == {"finished": True, "error": "Cancelled", "outcome": True}
    assert record["nothing_to_cancel"] is False


def test_modal_run_passes_other_keys_and_esc_elsewhere_through(release):
    record = scenario(release, "modal")
    assert record["started"] == ["RUNNING_MODAL"] and record["panel_running"]
    assert record["esc_elsewhere"] == ["PASS_THROUGH"] and not record["esc_elsewhere_cancelled"]
    assert record["key_passes"] == ["PASS_THROUGH"]


def test_modal_run_finishes_on_its_timer_and_builds_the_result(release):
    finished = scenario(release, "modal")["finished"]
    assert finished["result"] == ["FINISHED"] and finished["ticks"] >= 1
    assert not finished["panel_running"] and finished["progress"] == 1.0
    assert finished["new_objects"] >= 3  # two cameras and the splats


def test_esc_over_the_starting_area_cancels_and_changes_nothing(release):
    record = scenario(release, "modal")
    assert record["esc_here"] == ["RUNNING_MODAL"]
    assert record["cancelled"]["result"] == ["CANCELLED"] and record["cancelled"]["unchanged"]
    assert "Cancelled" in record["cancelled"]["summary"]


def test_cancel_does_not_wait_for_the_background_thread(release):
    record = scenario(release, "modal")
    # The job ignored the cancel; cancel() waited for it once, at most CANCEL_WAIT_S, and
    # returned while it still ran.
    assert record["cancel_waits"] == [record["cancel_limit_s"]] and record["cancel_limit_s"] <= 0.1
    assert record["job_still_running_after_cancel"]


def test_a_job_that_ends_after_its_operator_was_cancelled_frees_the_next_run(release):
    record = scenario(release, "modal")
    assert record["cancel_after_end"] is False  # nothing left to cancel
    assert record["next_run"] == "started"
