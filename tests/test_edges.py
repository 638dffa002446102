"""Failures at the edges of the command line, on real files and real subprocesses: the
output checked before any work, output sets that appear whole or not at all, one-line
errors, and bad numbers in files.
"""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from yonosplat.io.ply import write_ply

SAMPLES = Path(__file__).resolve().parents[1] / "backend" / "yonosplat" / "assets" / "samples" / "scene"
IMAGES = [str(SAMPLES / "view_00.jpg"), str(SAMPLES / "view_03.jpg")]
OUTPUT_SET = ["colmap", "gaussians.ply", "preview.png", "report.json", "transforms.json"]


def yonosplat(*args: str, timeout: float = 600, prefix: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    return subprocess.run([*prefix, sys.executable, "-m", "yonosplat.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def one_line_error(done: subprocess.CompletedProcess, *fragments: str) -> str:
    """The single line a failed command prints, checked for its fragments and the absence of a traceback."""
    progress = re.compile(r"^[\w-]+:\s+\d+%\|")  # tqdm's bar, also on stderr
    lines = [line for line in done.stderr.splitlines() if line.strip() and not progress.match(line)]
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


# ------------------------------------------------------------------ 1: outputs checked first

def test_a_file_in_the_way_of_out_is_reported_before_inputs_or_model(tmp_path):
    blocker = tmp_path / "existing_file.txt"
    blocker.write_text("keep me")
    # The input and the checkpoint are broken too: the output is checked before either is read.
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"not a jpeg")
    for command in (["reconstruct", str(broken), "--checkpoint", str(tmp_path / "missing.ckpt"), "--out", str(blocker)],
                    ["render", "--ply", str(tmp_path / "missing.ply"), "--cameras", str(tmp_path / "missing.json"),
                     "--out", str(blocker)]):
        one_line_error(yonosplat(*command), "existing_file.txt", "in the way")
    assert blocker.read_text() == "keep me"


def test_a_file_where_a_parent_folder_should_be_is_reported(tmp_path):
    (tmp_path / "a_file").write_text("x")
    done = yonosplat("reconstruct", *IMAGES, "--preset", "tiny", "--out", str(tmp_path / "a_file" / "sub" / "out"))
    one_line_error(done, "a_file", "cannot be created")


def test_read_only_file_system_is_one_line_before_any_work(tmp_path):
    if shutil.which("unshare") is None:
        pytest.fail("util-linux 'unshare' is needed to mount a read-only file system for this test")
    mount = tmp_path / "readonly"
    mount.mkdir()
    script = (f"mount -t tmpfs -o ro tmpfs {mount} && exec {sys.executable} -m yonosplat.cli reconstruct "
              f"{' '.join(IMAGES)} --preset tiny --out {mount / 'out'}")
    done = subprocess.run(["unshare", "-m", "-r", "sh", "-c", script], capture_output=True, text=True, timeout=300)
    one_line_error(done, str(mount / "out"), "Read-only file system")


def test_folder_with_other_files_is_refused_and_kept(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "my_notes.txt").write_text("mine")
    (out / ".gitkeep").write_text("")
    one_line_error(yonosplat("reconstruct", *IMAGES, "--preset", "tiny", "--out", str(out)), ".gitkeep, my_notes.txt")
    assert sorted(p.name for p in out.iterdir()) == [".gitkeep", "my_notes.txt"]


def test_colmap_as_a_plain_file_in_an_old_output_set_is_replaced(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "colmap").write_text("an old, broken output")
    done = yonosplat("reconstruct", *IMAGES, "--preset", "tiny", "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir()) == OUTPUT_SET and (out / "colmap").is_dir()
    assert not list(tmp_path.glob(".out.*"))  # no staging folder left beside it


# ------------------------------------------------------------------ 2: whole output sets

def test_sigkill_while_writing_leaves_the_old_set_or_the_new_one(tmp_path):
    out = tmp_path / "out"
    done = yonosplat("reconstruct", *IMAGES, "--preset", "tiny", "--out", str(out))
    assert done.returncode == 0, done.stderr
    old_report = (out / "report.json").read_text()
    three = [str(SAMPLES / f"view_0{i}.jpg") for i in range(3)]
    outcomes = []
    for delay in (0.0, 0.05, 0.15, 0.4, None):  # None: let it finish
        process = subprocess.Popen([sys.executable, "-m", "yonosplat.cli", "reconstruct", *three, "--preset", "tiny",
                                    "--prune", "0", "--out", str(out)],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        if delay is not None:
            deadline = time.monotonic() + 300
            while not list(tmp_path.glob(".out.*.partial")) and process.poll() is None:
                assert time.monotonic() < deadline
                time.sleep(0.005)
            time.sleep(delay)
            process.send_signal(signal.SIGKILL)
        process.wait(timeout=300)
        assert sorted(p.name for p in out.iterdir()) == OUTPUT_SET  # always a complete set
        report = json.loads((out / "report.json").read_text())
        views = report["views"]
        assert views in (2, 3)
        if views == 2:
            assert (out / "report.json").read_text() == old_report
        outcomes.append(views)
        from yonosplat.io.ply import read_ply

        assert len(read_ply(out / "gaussians.ply").means) == report["gaussians"]  # the PLY matches its report
    assert outcomes[0] == 2 and outcomes[-1] == 3, outcomes  # killed at once: old; finished: new


# ------------------------------------------------------------------ 3: bad numbers in files

def _gaussians(count=20, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(count, 4))
    return dict(means=rng.normal(size=(count, 3)), scales=rng.uniform(0.05, 0.2, (count, 3)),
                rotations=q / np.linalg.norm(q, axis=1, keepdims=True), opacities=rng.uniform(0.2, 0.9, count),
                sh=rng.normal(size=(count, 4, 3)) * 0.3)


def _raw_ply(path: Path, column: str, value: float, rows=slice(None)) -> None:
    """A valid PLY, then one stored column overwritten in the file (bypassing the writer's own checks)."""
    write_ply(path, **_gaussians())
    raw = bytearray(path.read_bytes())
    header_end = raw.index(b"end_header\n") + len(b"end_header\n")
    names = [line.split()[-1] for line in raw[:header_end].decode().splitlines() if line.startswith("property")]
    table = np.frombuffer(bytes(raw[header_end:]), dtype=np.float32).reshape(-1, len(names)).copy()
    table[rows, names.index(column)] = value
    path.write_bytes(bytes(raw[:header_end]) + table.tobytes())


@pytest.mark.parametrize("column, value, fragments", [
    ("x", np.nan, ("NaN or infinite", "x y z", "vertex 0")),
    ("f_rest_3", np.inf, ("NaN or infinite", "f_rest", "vertex 0")),
    ("scale_1", 1e4, ("too large", "vertex 0")),
])
def test_non_finite_and_overflowing_ply_values_are_errors(tmp_path, column, value, fragments):
    ply = tmp_path / "bad.ply"
    _raw_ply(ply, column, value)
    (tmp_path / "cams.json").write_text(json.dumps({"fl_x": 50, "fl_y": 50, "cx": 16, "cy": 12, "w": 32, "h": 24,
                                                    "frames": [{"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}]}))
    done = yonosplat("render", "--ply", str(ply), "--cameras", str(tmp_path / "cams.json"), "--out", str(tmp_path / "r"))
    one_line_error(done, "bad.ply", *fragments)
    assert "RuntimeWarning" not in done.stdout + done.stderr
    assert not (tmp_path / "r").exists()


def test_non_finite_colmap_intrinsics_name_the_line(tmp_path):
    from yonosplat.errors import InputError
    from yonosplat.io.cameras import read_colmap_text

    (tmp_path / "cameras.txt").write_text("1 PINHOLE 64 48 nan 50 32 24\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n")
    with pytest.raises(InputError, match=r"cameras.txt line 1 \(camera 1\): fx=nan is not a finite number"):
        read_colmap_text(tmp_path)


# ------------------------------------------------------------------ 4: degenerate inputs

def test_images_smaller_than_a_patch_are_an_error(tmp_path):
    from PIL import Image

    for i in range(2):
        Image.new("RGB", (1, 1), (i * 100, 50, 50)).save(tmp_path / f"tiny_{i}.png")
    done = yonosplat("reconstruct", str(tmp_path / "tiny_0.png"), str(tmp_path / "tiny_1.png"), "--preset", "tiny",
                     "--out", str(tmp_path / "out"))
    one_line_error(done, "tiny_0.png", "1x1 pixels", "patch")
    assert not (tmp_path / "out").exists()


def test_small_images_are_a_warning(tmp_path):
    from PIL import Image

    rng = np.random.default_rng(3)
    for i in range(2):
        Image.fromarray(rng.integers(0, 255, (20, 24, 3), dtype=np.uint8)).save(tmp_path / f"small_{i}.png")
    done = yonosplat("reconstruct", str(tmp_path / "small_0.png"), str(tmp_path / "small_1.png"), "--preset", "tiny",
                     "--out", str(tmp_path / "out"))
    assert done.returncode == 0, done.stderr
    warnings = [line for line in done.stdout.splitlines() if line.startswith("warning: small_")]
    assert len(warnings) == 2 and "24x20 pixels" in warnings[0] and "blurry" in warnings[0]
    assert json.loads((tmp_path / "out" / "report.json").read_text())["warnings"] == [w[9:] for w in warnings]


def test_everything_pruned_is_a_warning_naming_the_threshold(tmp_path):
    # The threshold's range is [0, 1) (1 would drop every Gaussian by definition); just below it is allowed.
    done = yonosplat("reconstruct", *IMAGES, "--preset", "tiny", "--prune", "0.99999", "--out", str(tmp_path / "out"))
    assert done.returncode == 0, done.stderr
    assert "warning: no Gaussian is left" in done.stdout and "prune threshold 0.99999" in done.stdout
    assert "0 Gaussians from 2 views" in done.stdout


# ------------------------------------------------------------------ 6: messages

def test_one_view_is_singular(tmp_path):
    done = yonosplat("reconstruct", IMAGES[0], "--preset", "tiny", "--out", str(tmp_path / "out"))
    assert done.returncode == 0, done.stderr
    assert " from 1 view -> " in done.stdout


def test_a_folder_holding_only_a_video_says_to_pass_the_video(tmp_path):
    (tmp_path / "clip.mp4").write_bytes(b"\x00" * 16)
    line = one_line_error(yonosplat("reconstruct", str(tmp_path), "--preset", "tiny", "--out", str(tmp_path / "o")))
    assert "clip.mp4" in line and "pass the video itself" in line


def test_binary_garbage_as_colmap_names_the_file(tmp_path):
    from yonosplat.errors import InputError
    from yonosplat.io.cameras import read_colmap_text

    (tmp_path / "cameras.txt").write_bytes(b"\xff\xfe\x00garbage")
    (tmp_path / "images.txt").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(InputError, match=r"cameras.txt: not a COLMAP text file"):
        read_colmap_text(tmp_path)


# ------------------------------------------------------------------ bugs look like bugs

def test_a_bug_is_one_line_and_the_traceback_comes_with_debug(tmp_path):
    code = ("import sys, yonosplat.commands.render as r, yonosplat.cli as c\n"
            "def broken(args):\n    raise KeyError('oops')\n"
            "r.run = broken\nsys.exit(c.main(sys.argv[1:]))")
    for debug in ((), ("--debug",)):
        done = subprocess.run([sys.executable, "-c", code, *debug, "render", "--ply", "a.ply", "--cameras", "b.json",
                               "--out", str(tmp_path / "r")], capture_output=True, text=True, timeout=120)
        assert done.returncode == 1
        assert "internal error (a bug" in done.stderr and "KeyError" in done.stderr
        assert ("Traceback" in done.stderr) == bool(debug)
        if not debug:
            assert len(done.stderr.strip().splitlines()) == 1 and "--debug" in done.stderr


@pytest.mark.parametrize("command", [
    ["train", "--preset", "tiny", "--data", "missing_data", "--steps", "1"],
    ["eval", "--preset", "tiny", "--data", "missing_data", "--index", "missing.json"],
    ["make-data", "--engine", "raycast", "--scenes", "1"],
])
def test_commands_that_add_to_their_folder_check_it_first(tmp_path, command):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    # The inputs are missing too: the output is checked before them.
    one_line_error(yonosplat(*command, "--out", str(blocker / "out")), "a_file", "cannot be created")


def test_an_old_set_left_aside_by_a_run_killed_mid_swap_is_put_back(tmp_path):
    """Where no atomic exchange exists, the old set is moved aside before the new one moves in;
    a kill between the two renames leaves it there, and the next run restores it first."""
    from yonosplat.io.output_set import OutputSet, _aside

    out = tmp_path / "out"
    (tmp_path / ".out.old-set").mkdir()
    (tmp_path / ".out.old-set" / "report.json").write_text("old")
    assert _aside(out) == tmp_path / ".out.old-set"
    outputs = OutputSet(out, ("report.json",))
    outputs.check()
    with pytest.raises(RuntimeError), outputs.staging() as folder:
        (folder / "report.json").write_text("new")
        raise RuntimeError("the run fails before its set is complete")
    assert (out / "report.json").read_text() == "old" and not _aside(out).exists()
