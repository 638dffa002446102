"""`yonosplat reconstruct` and friends, run as real subprocesses on real files; and how the
edges (cli.main and the worker) sort errors: the user's to fix, or a bug."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from yonosplat.io.cameras import read_transforms
from yonosplat.io.ply import read_ply

SAMPLES = Path(__file__).resolve().parents[1] / "backend" / "yonosplat" / "assets" / "samples" / "scene"


def yonosplat(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "2"))
    return subprocess.run([sys.executable, "-m", "yonosplat.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


@pytest.fixture(scope="module")
def posed_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("posed")
    done = yonosplat("reconstruct", str(SAMPLES), "--views", "3", "--cameras", str(SAMPLES / "transforms.json"),
                     "--preset", "tiny", "--prune", "0", "--out", str(out))
    assert done.returncode == 0, done.stderr
    return out, done


def test_reconstruct_writes_every_output(posed_run):
    out, done = posed_run
    for name in ("gaussians.ply", "transforms.json", "preview.png", "report.json"):
        assert (out / name).is_file(), name
    assert list((out / "colmap").rglob("images.txt")), "COLMAP text model missing"
    report = json.loads((out / "report.json").read_text())
    assert report["views"] == 3 and report["poses_given"] and report["intrinsics_given"]
    assert report["model_trained"] is False and "untrained" in done.stdout
    cloud = read_ply(out / "gaussians.ply")
    assert len(cloud.means) == report["gaussians"] == 3 * 224 * 224  # --prune 0 keeps one per pixel
    assert {"network_s", "total_s", "model_load_s"} <= set(report["timings"])


def test_cameras_written_are_the_given_ones_in_input_order(posed_run):
    out, _ = posed_run
    given = {Path(f.file_path).name: f for f in read_transforms(SAMPLES / "transforms.json")}
    written = read_transforms(out / "transforms.json")
    names = [Path(f.file_path).name for f in written]
    assert names == sorted(names) and len(names) == 3  # evenly spaced samples, input order
    for frame in written:
        assert np.allclose(frame.c2w, given[Path(frame.file_path).name].c2w, atol=1e-5)
        assert np.allclose(frame.K, given[Path(frame.file_path).name].K, atol=1e-3)


def test_pose_free_run_puts_the_first_camera_at_the_origin(tmp_path):
    done = yonosplat("reconstruct", str(SAMPLES / "view_00.jpg"), str(SAMPLES / "view_03.jpg"),
                     "--preset", "tiny", "--out", str(tmp_path))
    assert done.returncode == 0, done.stderr
    frames = read_transforms(tmp_path / "transforms.json")
    assert [Path(f.file_path).name for f in frames] == ["view_00.jpg", "view_03.jpg"]
    assert np.allclose(frames[0].c2w, np.eye(4), atol=1e-5)
    assert not json.loads((tmp_path / "report.json").read_text())["poses_given"]


def test_bad_inputs_get_clear_errors(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    done = yonosplat("reconstruct", str(tmp_path / "notes.txt"), "--preset", "tiny", "--out", str(tmp_path / "o"))
    assert done.returncode == 2 and "notes.txt" in done.stderr
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    done = yonosplat("reconstruct", str(SAMPLES / "view_00.jpg"), str(tmp_path / "broken.jpg"), "--preset", "tiny",
                     "--out", str(tmp_path / "o"))
    assert done.returncode == 2 and "broken.jpg" in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "o" / "gaussians.ply").exists()
    done = yonosplat("reconstruct", str(tmp_path / "broken.jpg"), "--cameras", str(SAMPLES / "transforms.json"),
                     "--preset", "tiny", "--out", str(tmp_path / "o"))
    assert done.returncode == 2


def test_unmatched_cameras_are_named(tmp_path):
    image = tmp_path / "elsewhere.jpg"
    image.write_bytes((SAMPLES / "view_00.jpg").read_bytes())
    done = yonosplat("reconstruct", str(image), str(SAMPLES / "view_01.jpg"), "--cameras",
                     str(SAMPLES / "transforms.json"), "--preset", "tiny", "--out", str(tmp_path / "o"))
    assert done.returncode == 2 and "elsewhere.jpg" in done.stderr


def test_corrupt_checkpoint_is_reported(tmp_path):
    bad = tmp_path / "model.ckpt"
    bad.write_bytes(b"PK\x03\x04 truncated")
    done = yonosplat("reconstruct", str(SAMPLES / "view_00.jpg"), "--checkpoint", str(bad), "--out", str(tmp_path / "o"))
    assert done.returncode == 2 and "model.ckpt" in done.stderr and "Traceback" not in done.stderr


# ------------------------------------------------------------------ the user's mistake or a bug

@pytest.fixture
def cli_main(monkeypatch):
    """cli.main in this process; the warning hook it installs is put back afterwards."""
    import warnings

    from yonosplat import cli

    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)
    return cli.main


def _failing_render(monkeypatch, exc: Exception) -> None:
    import yonosplat.commands.render as render

    def run(args):
        raise exc

    monkeypatch.setattr(render, "run", run)  # build_parser binds render.run when main calls it


def _render_argv(tmp_path, *extra: str) -> list[str]:
    return [*extra, "render", "--ply", str(tmp_path / "missing.ply"), "--cameras", str(tmp_path / "missing.json"),
            "--out", str(tmp_path / "frames")]


def test_a_plain_value_error_in_a_command_is_a_bug(cli_main, monkeypatch, tmp_path, capsys):
    _failing_render(monkeypatch, ValueError("a shape that cannot happen"))
    assert cli_main(_render_argv(tmp_path)) == 1
    err = capsys.readouterr().err
    assert err.strip().splitlines() == ["yonosplat render: internal error (a bug, please report it): "
                                        "ValueError: a shape that cannot happen; rerun with --debug for the traceback"]
    assert cli_main(_render_argv(tmp_path, "--debug")) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "internal error (a bug" in err


def test_an_input_error_in_a_command_is_the_users_to_fix(cli_main, monkeypatch, tmp_path, capsys):
    from yonosplat.errors import CheckpointError, InputError

    for exc in (InputError("--thing 3: give a number below 2"), CheckpointError("model.ckpt: truncated")):
        _failing_render(monkeypatch, exc)
        assert cli_main(_render_argv(tmp_path, "--debug")) == 2
        assert capsys.readouterr().err.strip().splitlines() == [f"yonosplat render: error: {exc}"]


def test_a_real_input_error_exits_2_naming_the_file(cli_main, tmp_path, capsys):
    assert cli_main(_render_argv(tmp_path)) == 2
    err = capsys.readouterr().err
    assert err.startswith("yonosplat render: error: ") and "missing.ply" in err and "Traceback" not in err


@pytest.mark.parametrize("option, message", [
    (["--device", "gpu"], "error: --device 'gpu' is not a device; use auto, cpu, cuda, cuda:N or mps"),
    (["--preset", "huge"], "error: --preset 'huge': choose one of compact, official, small, tiny"),
    (["--image-size", "100"], "error: --image-size 100x100: both sides must be multiples of the network's 14-pixel"),
])
def test_bad_train_options_exit_2_naming_them(cli_main, tmp_path, capsys, option, message):
    assert cli_main(["train", "--preset", "tiny", "--data", str(SAMPLES), "--steps", "1", "--out",
                     str(tmp_path / "run"), *option]) == 2
    assert message in capsys.readouterr().err


def test_the_worker_sends_a_bug_with_its_traceback_and_a_user_error_without():
    import io
    from types import SimpleNamespace

    from yonosplat.errors import InputError
    from yonosplat.worker import protocol
    from yonosplat.worker.client import RemoteError, WorkerClient
    from yonosplat.worker.server import WorkerServer, _Job

    replies = {}
    for name, exc in (("bug", ValueError("index out of range")), ("user", InputError("view.jpg: not an image"))):
        out, log = io.BytesIO(), []
        server = WorkerServer(io.BytesIO(), out, log=log.append)

        def fail(message, job, exc=exc):
            raise exc

        # What a job thread runs: the handler, then the reply.
        server._run(_Job(1, protocol.RECONSTRUCT), fail, protocol.Message(protocol.RECONSTRUCT, {"id": 1}))
        out.seek(0)
        replies[name] = protocol.read_message(out)
        assert ("Traceback" in "\n".join(log)) == (name == "bug")  # the worker's log (stderr)

    bug, user = replies["bug"], replies["user"]
    assert bug.type == user.type == protocol.ERROR
    assert bug.get("user_error") is False and "Traceback" in bug.get("traceback")
    assert user.get("user_error") is True and user.get("error_type") == "InputError" and not user.get("traceback")
    # The client side: a bug is a RemoteError saying so, a user error is raised as itself.
    client = SimpleNamespace(command="yonosplat worker")
    as_raised = WorkerClient._remote_error(client, bug)
    assert isinstance(as_raised, RemoteError) and "internal error in the worker" in str(as_raised)
    assert "ValueError: index out of range" in str(as_raised) and "Traceback" in as_raised.remote_traceback
    as_raised = WorkerClient._remote_error(client, user)
    assert isinstance(as_raised, InputError) and str(as_raised) == "view.jpg: not an image"
