"""The dependency installer behind Preferences > Install Dependencies (no network: real
pip installs a local package offline into a target folder)."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy
import pytest
from yonosplat.errors import Cancelled

from yonosplat_addon import backend_path, deps_install, runner


def test_pip_command_pins_cpu_torch_and_blenders_numpy(tmp_path, repo_root):
    argv = deps_install.pip_command(str(tmp_path / "site"))
    assert argv[:4] == [sys.executable, "-m", "pip", "install"]
    assert argv[argv.index("--target") + 1] == str(tmp_path / "site")
    assert argv[argv.index("--extra-index-url") + 1] == "https://download.pytorch.org/whl/cpu"
    # The pin is the one in tools/requirements.txt, the project's only list of exact versions.
    torch_pin = next(line for line in (repo_root / "tools" / "requirements.txt").read_text().splitlines()
                     if line.startswith("torch=="))
    # The other packages as the backend's pyproject.toml states them (its dependencies list).
    import tomllib

    stated = tomllib.loads((repo_root / "backend" / "pyproject.toml").read_text())["project"]["dependencies"]
    needed = [r for r in stated if r.split(">")[0].split("<")[0].split("=")[0] in
              ("safetensors", "tqdm", "opencv-python-headless", "pillow", "scikit-image")]
    assert len(needed) == 5
    for requirement in (torch_pin, *needed, "huggingface_hub", f"numpy=={numpy.__version__}"):
        assert requirement in argv


def test_a_project_file_without_the_package_names_the_file(tmp_path):
    project = tmp_path / "pyproject.toml"
    project.write_text('[project]\ndependencies = ["pillow>=10", "scikit-image"]\n')
    assert backend_path.backend_requirement("Pillow", str(project)) == "pillow>=10"
    assert backend_path.backend_requirement("scikit-image", str(project)) == "scikit-image"
    with pytest.raises(LookupError, match="names no tqdm"):
        backend_path.backend_requirement("tqdm", str(project))


def test_a_pins_file_without_the_package_names_the_file(tmp_path):
    pins = tmp_path / "requirements.txt"
    pins.write_text("# comment\nnumpy==1.26.4  # why\ntorchvision==0.1\n")
    assert backend_path.pinned("NumPy", str(pins)) == "numpy==1.26.4"
    with pytest.raises(LookupError, match=f"{pins} pins no torch"):
        backend_path.pinned("torch", str(pins))


def test_pip_install_runs_in_a_subprocess_with_progress_and_outcome(tmp_path):
    package = tmp_path / "pkg"
    (package / "yonosplat_probe").mkdir(parents=True)
    (package / "yonosplat_probe" / "__init__.py").write_text("VALUE = 42\n")
    (package / "pyproject.toml").write_text(
        '[build-system]\nrequires = ["setuptools"]\nbuild-backend = "setuptools.build_meta"\n'
        '[project]\nname = "yonosplat-probe"\nversion = "1.0"\n'
        '[tool.setuptools]\npackages = ["yonosplat_probe"]\n'
    )
    target = tmp_path / "site"
    argv = [sys.executable, "-m", "pip", "install", "--no-index", "--no-build-isolation",
            "--disable-pip-version-check", "--target", str(target), str(package)]
    job = deps_install.PipInstall(argv).start()
    assert job.wait(300)
    assert job.error is None, "\n".join(job.lines)
    assert job.outcome.startswith("dependencies installed")
    assert job.stage.startswith("Successfully installed")  # pip's last step, as progress
    assert any(line.startswith("Successfully installed") for line in job.lines)
    probe = subprocess.run([sys.executable, "-c", "import yonosplat_probe; print(yonosplat_probe.VALUE)"],
                           capture_output=True, text=True, env={"PYTHONPATH": str(target)})
    assert probe.stdout.strip() == "42"


def test_failing_pip_gives_a_clear_outcome(tmp_path):
    argv = [sys.executable, "-m", "pip", "install", "--no-index", "--target", str(tmp_path / "t"),
            "no-such-package-yonosplat"]
    job = deps_install.PipInstall(argv, bootstrap_pip=False)
    with pytest.raises(runner.SetupError, match=r"pip failed \(exit code") as info:
        job.run_sync()
    assert "no-such-package-yonosplat" in str(info.value).lower()


def test_cancel_stops_pip(tmp_path):
    # A "pip" that would run for a minute: cancelling must end it and report Cancelled.
    argv = [sys.executable, "-c", "import time; print('Collecting slow', flush=True); time.sleep(60)"]
    job = deps_install.PipInstall(argv, bootstrap_pip=False).start()
    deadline = time.monotonic() + 30
    while job._process is None and time.monotonic() < deadline:
        time.sleep(0.05)
    job.cancel()
    assert job.wait(30)
    assert isinstance(job.error, Cancelled)


def test_missing_modules_are_found_without_importing_them(repo_root):
    assert backend_path.missing_modules() == []  # the project's .venv has everything
    code = ("import sys; from yonosplat_addon import backend_path; backend_path.missing_modules(); "
            "print('torch' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(repo_root))
    assert result.stdout.strip() == "False", result.stderr


def test_without_torch_a_run_says_what_is_missing_and_how_to_install_it(repo_root, tmp_path):
    # sys.modules[name] = None is how Python marks a module as unavailable.
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "from yonosplat_addon import backend_path, runner\n"
        "print(backend_path.missing_modules())\n"
        f"req = runner.ReconstructionRequest(inputs=[{str(tmp_path)!r}])\n"
        "try:\n    runner.run_reconstruction(req)\nexcept RuntimeError as exc:\n    print(exc)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(repo_root))
    lines = result.stdout.strip().splitlines()
    assert lines[0] == "['torch']", result.stderr
    assert "the backend needs torch" in lines[1] and "Install dependencies" in lines[1]
