"""Shared pytest fixtures (kept small).

- ``repo_root``: the repository root (Path).
- ``extension_zip``: the repository zipped as an installable Blender extension, built
  once per session with tools/build_extension.py.
- ``run_bpy``: run a Python file in a fresh ``.venv`` Python with bpy, with
  BLENDER_USER_RESOURCES pointing at a scratch folder (it must be set before bpy
  starts, hence a subprocess); returns the CompletedProcess.
- ``BLENDER_VERSIONS`` and ``blender_python(version)``: the Blender releases the add-on
  is tested on and the Python of each. 5.0.1 is the ``.venv`` itself; the others are
  the bpy-only environments of tools/setup_blender.sh. YONOSPLAT_BLENDER_VERSIONS
  (space-separated) chooses them, e.g. "5.1.2 5.2.3" for the releases CI skips.
- marker ``cuda``: tests that need a CUDA GPU, skipped where torch sees none (the CI);
  tools/gpu_run.sh runs them on a GPU machine (docs/gpu_run.md).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
VENV_BLENDER = "5.0.1"  # the bpy of .venv (tools/requirements.txt)
DEFAULT_BLENDER_VERSIONS = ("4.5.18", "5.0.1", "5.3.0")  # what .ci/run tests; the manifest's minimum is the first
BLENDER_VERSIONS = os.environ.get("YONOSPLAT_BLENDER_VERSIONS", " ".join(DEFAULT_BLENDER_VERSIONS)).split()


def blender_python(version: str) -> str:
    """The Python with bpy ``version``; a missing environment fails the test, never skips it."""
    if version == VENV_BLENDER:
        return sys.executable
    python = REPO_ROOT / ".venv-blender" / version / "bin" / "python"
    if not python.is_file():
        pytest.fail(f"no Blender {version} environment at {python.parent.parent}: "
                    f"run 'bash tools/setup_blender.sh {version}' (tools/test.sh does it for the default releases)")
    return str(python)


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def extension_zip(tmp_path_factory) -> Path:
    sys.path.insert(0, str(REPO_ROOT / "tools"))
    try:
        import build_extension
    finally:
        sys.path.pop(0)
    return build_extension.build(tmp_path_factory.mktemp("extension") / "yonosplat.zip")


@pytest.fixture(scope="session")
def run_bpy(tmp_path_factory):
    def run(script: str | os.PathLike, *args: str, timeout: float = 600, env: dict | None = None):
        resources = tmp_path_factory.mktemp("blender_user")
        full_env = dict(os.environ, BLENDER_USER_RESOURCES=str(resources), PYTHONUNBUFFERED="1")
        full_env.update(env or {})
        return subprocess.run(
            [sys.executable, str(script), *map(str, args)],
            capture_output=True, text=True, timeout=timeout, env=full_env, cwd=str(REPO_ROOT),
        )

    return run


def pytest_configure(config):
    config.addinivalue_line("markers", "cuda: needs a CUDA GPU; skipped without one (tools/gpu_run.sh runs them on one)")


def pytest_collection_modifyitems(config, items):
    marked = [item for item in items if item.get_closest_marker("cuda")]
    if not marked:
        return
    import torch

    if not torch.cuda.is_available():
        skip = pytest.mark.skip(reason="needs a CUDA GPU (tools/gpu_run.sh runs the cuda tests on one; docs/gpu_run.md)")
        for item in marked:
            item.add_marker(skip)
