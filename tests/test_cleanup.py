"""Clean-up filters (yonosplat.edit) and `yonosplat filter`, against PlayCanvas splat-transform.

splat-transform filters a PLY in its engine's frame: the file's turned 180 degrees about z
(x and y negated, its `Transform.PLY`). Ours filter in the file's own frame, so the same
box, sphere or x/y threshold is given to ours with x and y negated; values that the turn
does not touch (opacity, scales, colours, z) are given as they are.
"""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest
from test_formats import scene, splat_transform

from yonosplat.core import GaussianScene
from yonosplat.edit import (Step, apply_steps, cluster_mask, decimate_mask, finite_mask, floaters_mask, in_box_mask,
                            in_sphere_mask, size_mask, value_mask)
from yonosplat.errors import InputError
from yonosplat.io.ply import read_ply, write_ply


def filter_command(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "yonosplat.cli", "filter", *args], capture_output=True, text=True,
                          timeout=300)


def positions(cloud: GaussianScene) -> np.ndarray:
    """The splats' positions as sorted rows of bytes: equal sets of splats give equal arrays."""
    return np.sort(np.ascontiguousarray(cloud.means, dtype=np.float32).view("V12").ravel())


# (splat-transform's options, ours for the same splats)
SAME_FILTERS = {
    "opacity": (["-V", "opacity,gt,0.3"], ["--filter-value", "opacity,gt,0.3"]),
    "opacity_raw": (["-V", "opacity_raw,lte,-0.5"], ["--filter-value", "opacity_raw,lte,-0.5"]),
    "scale": (["-V", "scale_1,lt,0.03"], ["--filter-value", "scale_1,lt,0.03"]),
    "scale_raw": (["-V", "scale_0_raw,gte,-3.5"], ["--filter-value", "scale_0_raw,gte,-3.5"]),
    "colour": (["-V", "f_dc_2,gt,0.55"], ["--filter-value", "f_dc_2,gt,0.55"]),
    "x": (["-V", "x,lt,0.2"], ["--filter-value", "x,gt,-0.2"]),
    "z": (["-V", "z,gte,0.1"], ["--filter-value", "z,gte,0.1"]),
    "box": (["-B", "-0.5,-0.6,-0.4,0.5,0.7,0.3"], ["--filter-box", "-0.5,-0.7,-0.4,0.5,0.6,0.3"]),
    "sphere": (["-S", "0.2,-0.1,0.3,0.6"], ["--filter-sphere", "-0.2,0.1,0.3,0.6"]),
    "chain": (["-V", "opacity,gte,0.2", "-S", "0,0,0,0.9", "-B", "-1,-0.2,-1,1,1,1", "-H", "1"],
              ["--filter-value", "opacity,gte,0.2", "--filter-sphere", "0,0,0,0.9", "--filter-box", "-1,-1,-1,1,0.2,1",
               "--filter-harmonics", "1"]),
}


@pytest.mark.parametrize("case", sorted(SAME_FILTERS))
def test_value_box_and_sphere_keep_what_splat_transform_keeps(tmp_path, case):
    theirs, ours = SAME_FILTERS[case]
    write_ply(tmp_path / "source.ply", scene(count=20000, degree=3, seed=3))
    splat_transform(str(tmp_path / "source.ply"), *theirs, str(tmp_path / "theirs.ply"))
    done = filter_command(str(tmp_path / "source.ply"), str(tmp_path / "ours.ply"), *ours)
    assert done.returncode == 0, done.stderr
    kept_theirs, kept_ours = read_ply(tmp_path / "theirs.ply"), read_ply(tmp_path / "ours.ply")
    assert 0 < kept_ours.num_gaussians < 20000  # the filter did something, and left something
    assert kept_ours.num_gaussians == kept_theirs.num_gaussians
    np.testing.assert_array_equal(positions(kept_ours), positions(kept_theirs))
    assert kept_ours.sh_degree == kept_theirs.sh_degree
    assert f"-> {kept_ours.num_gaussians:,} Gaussians" in done.stdout


def test_sh_reduction_keeps_the_lower_bands_as_splat_transform_does(tmp_path):
    source = scene(count=2000, degree=3, seed=4)
    write_ply(tmp_path / "source.ply", source)
    splat_transform(str(tmp_path / "source.ply"), "-H", "2", str(tmp_path / "theirs.ply"))
    assert filter_command(str(tmp_path / "source.ply"), str(tmp_path / "ours.ply"), "--filter-harmonics", "2"
                          ).returncode == 0
    ours, theirs = read_ply(tmp_path / "ours.ply"), read_ply(tmp_path / "theirs.ply")
    np.testing.assert_array_equal(ours.sh, source.sh[:, :9])
    order = np.lexsort(theirs.means.T), np.lexsort(ours.means.T)
    np.testing.assert_allclose(theirs.sh[order[0]], ours.sh[order[1]], atol=1e-6)


def test_sh_reduction_reads_only_the_bands_it_keeps_unless_a_value_filter_needs_more(tmp_path):
    source = scene(count=2000, degree=3, seed=5)
    write_ply(tmp_path / "source.ply", source)
    whole = read_ply(tmp_path / "source.ply", max_sh_degree=None)
    for degree in (0, 1, 2, 3):  # what read_ply(max_sh_degree=...) gives is the full read, reduced
        part = read_ply(tmp_path / "source.ply", max_sh_degree=degree)
        np.testing.assert_array_equal(part.sh, whole.sh[:, :(degree + 1) ** 2])
        np.testing.assert_array_equal(part.means, whole.means)
        assert part.extra.keys() == whole.extra.keys()  # the unread bands do not turn into extra columns
    # A value filter on a band the reduction drops still sees it when it comes first.
    done = filter_command(str(tmp_path / "source.ply"), str(tmp_path / "ours.ply"), "--filter-value",
                          "f_rest_40,gt,0", "--filter-harmonics", "1")
    assert done.returncode == 0, done.stderr
    kept = read_ply(tmp_path / "ours.ply")
    np.testing.assert_array_equal(kept.sh, source.sh[source.sh[:, 1 + 40 % 15, 40 // 15] > 0][:, :4])


def test_filter_writes_the_kept_rows_of_a_ply_as_they_are_extra_columns_included(tmp_path):
    source = scene(count=3000, degree=3, seed=6)
    label = np.arange(3000, dtype=np.float32) * 3
    write_ply(tmp_path / "source.ply", source, extra={"label": label})
    done = filter_command(str(tmp_path / "source.ply"), str(tmp_path / "ours.ply"), "--filter-value",
                          "opacity,gt,0.4", "--filter-harmonics", "2")
    assert done.returncode == 0, done.stderr
    keep = read_ply(tmp_path / "source.ply").opacities > 0.4
    kept, whole = read_ply(tmp_path / "ours.ply"), read_ply(tmp_path / "source.ply")
    for name in ("means", "scales", "rotations", "opacities"):
        np.testing.assert_array_equal(getattr(kept, name), getattr(whole, name)[keep])
    np.testing.assert_array_equal(kept.sh, whole.sh[keep][:, :9])
    np.testing.assert_array_equal(kept.extra["label"], label[keep])  # the row's other columns came along
    assert set(kept.extra) == {"label"}  # and no bookkeeping column


def test_box_keeps_its_faces_and_sphere_drops_its_surface():
    cloud = scene(count=6, degree=0)
    cloud.means[:] = [[0.5, 0, 0], [-0.25, 0, 0], [0.5000001, 0, 0], [0, 0.5, 0], [0, 0, 0], [0.3, 0.4, 0]]
    np.testing.assert_array_equal(in_box_mask(cloud, [-0.25, -1, -1], [0.5, 1, 1]), [1, 1, 0, 1, 1, 1])
    np.testing.assert_array_equal(in_sphere_mask(cloud, [0, 0, 0], 0.5), [0, 1, 0, 0, 1, 0])  # 0.3, 0.4: on it


def test_nan_filter_drops_every_non_finite_value_and_zero_rotations():
    cloud = scene(count=8, degree=1)
    cloud.means[1, 2] = np.nan
    cloud.sh[2, 3, 1] = np.inf
    cloud.scales[3, 0] = np.nan
    cloud.opacities[4] = np.nan
    cloud.rotations[5] = 0.0
    cloud.extra["confidence"] = np.array([1, 1, 1, 1, 1, 1, np.nan, 1], dtype=np.float32)
    np.testing.assert_array_equal(finite_mask(cloud), [1, 0, 0, 0, 0, 0, 0, 1])


def test_size_filter_by_value_and_by_largest_share():
    cloud = scene(count=1000, degree=0, seed=5)
    largest = cloud.scales.max(axis=1)
    np.testing.assert_array_equal(size_mask(cloud, max_size=0.04), largest <= 0.04)
    keep = size_mask(cloud, largest_percent=10)
    assert keep.sum() == 900 and largest[~keep].min() >= largest[keep].max()


def test_decimation_keeps_the_exact_count_of_most_important_splats():
    cloud = scene(count=1000, degree=1, seed=6)
    keep = decimate_mask(cloud, count=250)
    assert keep.sum() == 250
    ordered = np.sort(cloud.scales, axis=1)
    importance = cloud.opacities * ordered[:, 1] * ordered[:, 2]
    assert importance[keep].min() >= importance[~keep].max()
    assert decimate_mask(cloud, percent=40).sum() == 400
    assert decimate_mask(cloud, count=5000).all()


def surface_with_floaters(count=20000, floaters=200, seed=7):
    """A dense, opaque wavy sheet of splats and, planted in the empty space around it,
    faint isolated splats: floaters as a network leaves them. Returns (scene, is_floater)."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1, 1, (count, 2))
    sheet = np.column_stack([xy, 0.1 * np.sin(3 * xy[:, 0])])
    loose = rng.uniform(-1, 1, (floaters, 3)) * [1, 1, 0.6]
    loose[:, 2] += np.where(loose[:, 2] >= 0, 0.3, -0.3)  # at least 0.2 off the sheet
    q = rng.normal(size=(count + floaters, 4))
    cloud = GaussianScene(
        means=np.concatenate([sheet, loose]).astype(np.float32),
        scales=np.concatenate([rng.uniform(0.01, 0.03, (count, 3)), rng.uniform(0.01, 0.06, (floaters, 3))]
                              ).astype(np.float32),
        rotations=(q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32),
        opacities=np.concatenate([rng.uniform(0.5, 1.0, count), rng.uniform(0.01, 0.08, floaters)]).astype(np.float32),
        sh=(rng.normal(size=(count + floaters, 4, 3)) * 0.3).astype(np.float32))
    return cloud, np.arange(count + floaters) >= count


def test_floater_filter_catches_planted_floaters_and_keeps_the_surface():
    cloud, is_floater = surface_with_floaters()
    keep = floaters_mask(cloud, voxel_size=0.05)
    assert (~keep[is_floater]).mean() >= 0.95  # floaters caught
    assert keep[~is_floater].mean() >= 0.99  # surface kept


def test_cluster_filter_keeps_the_largest_cluster_or_the_seeds():
    rng = np.random.default_rng(8)
    big, small = rng.normal(0, 0.3, (4000, 3)), rng.normal(0, 0.1, (500, 3)) + [4, 0, 0]
    count = 4500
    cloud = GaussianScene(means=np.concatenate([big, small]).astype(np.float32),
                          scales=np.full((count, 3), 0.05, np.float32), rotations=np.tile([1, 0, 0, 0], (count, 1)
                                                                                           ).astype(np.float32),
                          opacities=np.full(count, 0.9, np.float32), sh=np.zeros((count, 1, 3), np.float32))
    in_big = np.arange(count) < 4000
    largest = cluster_mask(cloud, voxel_size=0.5)
    assert not largest[~in_big].any() and largest[in_big].mean() > 0.98  # lone outliers of a blob go too
    seeded = cluster_mask(cloud, voxel_size=0.5, seed=(4.2, 0, 0))
    assert not seeded[in_big].any() and seeded[~in_big].mean() > 0.98


def test_voxel_filters_on_a_grid_of_more_than_two_billion_voxels():
    # A sheet, and the same sheet 160 further on every axis: at a voxel of 1/16 the grid has
    # about 2600^3 cells, so its keys need int64 (numpy 1.x keeps an int32 array times an
    # int64 scalar in int32, and the keys would wrap). Positions on a 1/1024 lattice move
    # exactly, so the far sheet must be filtered exactly as it is alone. The sheet is faint,
    # so that its voxels are solid only with what neighbouring splats add to them.
    near, _ = surface_with_floaters(count=2000, floaters=60, seed=3)
    near.means = np.round(near.means * 1024) / 1024
    near.opacities = near.opacities * np.float32(0.1)
    far = GaussianScene(**{**near.arrays(), "means": near.means + np.float32(160.0)})
    both = GaussianScene(**{name: np.concatenate([getattr(near, name), getattr(far, name)])
                            for name in GaussianScene.PER_GAUSSIAN})
    half = near.num_gaussians
    for mask, options in ((floaters_mask, {"voxel_size": 1 / 16}),
                          (cluster_mask, {"voxel_size": 1 / 16, "seed": (160.0, 160.0, 160.0), "opacity_cutoff": 0.05})):
        alone = mask(far, **options)
        assert 0 < alone.sum() < half  # it removes some, keeps most
        np.testing.assert_array_equal(mask(both, **options)[half:], alone, err_msg=mask.__name__)


def test_voxel_filters_stop_when_asked_between_blocks():
    from yonosplat.errors import Cancelled

    cloud, _ = surface_with_floaters(count=3000, floaters=30, seed=5)
    asked = []
    for mask in (floaters_mask, cluster_mask):
        with pytest.raises(Cancelled, match="cancelled"):
            mask(cloud, stop=lambda: asked.append(1) or len(asked) > 1)  # the second block stops it
        asked.clear()
        np.testing.assert_array_equal(mask(cloud, stop=lambda: False), mask(cloud))


def test_voxel_filters_refuse_non_finite_or_degenerate_shapes():
    cloud, _ = surface_with_floaters(count=300, floaters=10, seed=4)
    for field, row in (("scales", [np.inf, 0.01, 0.01]), ("rotations", [0.0, 0.0, 0.0, 0.0]),
                       ("rotations", [np.nan, 0.0, 0.0, 1.0]), ("opacities", np.nan)):
        values = getattr(cloud, field).copy()
        values[5] = row
        broken = GaussianScene(**{**cloud.arrays(), field: values})
        for mask in (floaters_mask, cluster_mask):
            with pytest.raises(InputError, match="run the NaN filter first"):
                mask(broken)


def test_steps_run_in_order_and_a_step_that_removes_everything_is_an_error():
    cloud = scene(count=500, degree=3, seed=9)
    result, done = apply_steps(cloud, [Step("value", {"name": "opacity", "comparator": "gt", "value": 0.5}),
                                       Step("harmonics", {"degree": 1}), Step("decimate", {"count": 100})])
    assert result.num_gaussians == 100 and result.sh_degree == 1
    assert [removed for _, removed in done] == [int((cloud.opacities <= 0.5).sum()), 0,
                                                int((cloud.opacities > 0.5).sum()) - 100]
    with pytest.raises(InputError, match="the value filter would remove all 500 splats; nothing was changed"):
        apply_steps(cloud, [Step("value", {"name": "opacity", "comparator": "gt", "value": 0.99})])
    with pytest.raises(InputError, match="SH degree 3 is not available: these splats have SH degree 1"):
        apply_steps(result, [Step("harmonics", {"degree": 3})])
    with pytest.raises(InputError, match="box .* has no volume"):
        in_box_mask(cloud, [0, 0, 0], [1, 0, 1])
    with pytest.raises(InputError, match="no value named 'brightness'"):
        value_mask(cloud, "brightness", "gt", 1)


def test_filter_command_reports_bad_input_in_one_line_and_writes_nothing(tmp_path):
    write_ply(tmp_path / "s.ply", scene(count=300, degree=1))
    cases = {
        ("--filter-value", "opacity,gt,0.999"): "the value filter would remove all 300 splats",
        ("--filter-harmonics", "3"): "SH degree 3 is not available: these splats have SH degree 1",
        ("--filter-box", "1,2,3"): "--filter-box 1,2,3: expected six numbers",
        ("--filter-value", "opacity,gt,1.5"): "an opacity threshold must lie strictly between 0 and 1",
        (): "no filter given",
    }
    for args, message in cases.items():
        done = filter_command(str(tmp_path / "s.ply"), str(tmp_path / "out.ply"), *args)
        assert done.returncode == 2, (args, done.stderr)
        assert message in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert not (tmp_path / "out.ply").exists()


def test_floaters_and_decimation_run_on_any_format(tmp_path):
    cloud, _ = surface_with_floaters(count=3000, floaters=30)
    write_ply(tmp_path / "s.ply", cloud)
    done = filter_command(str(tmp_path / "s.ply"), str(tmp_path / "out.spz"), "--filter-floaters", "--decimate", "50%")
    assert done.returncode == 0, done.stderr
    assert "floater filter: removed" in done.stdout and "decimation: removed" in done.stdout
    from yonosplat.io.formats import read_splats

    kept = int(re.search(r"-> ([\d,]+) Gaussians", done.stdout).group(1).replace(",", ""))
    assert read_splats(tmp_path / "out.spz").num_gaussians == kept == 1500


def test_the_edit_module_imports_no_torch():
    done = subprocess.run([sys.executable, "-c", "import sys, yonosplat.edit, yonosplat.commands.filter; "
                           "print('torch' in sys.modules)"], capture_output=True, text=True, timeout=120)
    assert done.stdout.strip() == "False", done.stderr
