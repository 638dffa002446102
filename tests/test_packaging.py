"""A pip-installed backend works outside the checkout, its sources never reach back into
the add-on (yonosplat_addon) by path, and the data generator (datagen/) needs only bpy,
numpy and the standard library.

The installed case: a wheel of ./backend goes into a fresh venv with no dependencies of
its own; a .pth file lists .venv's site-packages for torch, numpy, bpy and the rest. A path
line in a .pth adds that folder but does not run the .pth files inside it, so .venv's
editable yonosplat, yonosplat_datagen and its path to the checkout (tools/setup.sh) stay
inactive: the fresh venv sees only the wheel's yonosplat.
"""

from __future__ import annotations

import ast
import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from conftest import REPO_ROOT

BACKEND_PACKAGE = REPO_ROOT / "backend" / "yonosplat"


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(bin folder, site-packages, run) of a fresh venv holding a wheel of ./backend."""
    root = tmp_path_factory.mktemp("installed")
    # Build from a copy so that the checkout gets no build/ folder.
    source = root / "backend-source"
    shutil.copytree(REPO_ROOT / "backend", source,
                    ignore=shutil.ignore_patterns("__pycache__", "build", "*.egg-info"))
    pip = [sys.executable, "-m", "pip", "--quiet", "--disable-pip-version-check"]
    subprocess.run([*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(root / "wheels"), str(source)],
                   check=True, capture_output=True, text=True)
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    # .venv's pip installs into the fresh venv (which has no pip of its own).
    subprocess.run([*pip, "--python", str(python), "install", "--no-deps", *map(str, (root / "wheels").glob("*.whl"))],
                   check=True, capture_output=True, text=True)
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                               check=True, capture_output=True, text=True).stdout.strip())
    (site / "dependencies-from-dot-venv.pth").write_text(sysconfig.get_path("purelib") + "\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env["PYTHONNOUSERSITE"] = "1"
    work = root / "work"  # outside the checkout: nothing is found through the current folder
    work.mkdir()

    def run(*args, timeout=300):
        return subprocess.run([*map(str, args)], capture_output=True, text=True, timeout=timeout, cwd=work, env=env)

    return venv / "bin", site, run


def test_the_fresh_venv_sees_only_the_installed_backend(installed):
    bin_dir, site, run = installed
    code = ("import importlib.util, json, yonosplat; print(json.dumps({'file': yonosplat.__file__, "
            "'found': {m: importlib.util.find_spec(m) is not None for m in ('yonosplat_addon', 'yonosplat_datagen', "
            "'bpy', 'torch')}}))")
    done = run(bin_dir / "python", "-c", code)
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout)
    assert Path(seen["file"]).is_relative_to(site), seen["file"]
    assert seen["found"] == {"yonosplat_addon": False, "yonosplat_datagen": False, "bpy": True, "torch": True}


def test_reconstruct_from_the_package_data(installed, tmp_path):
    from yonosplat.io.ply import read_ply

    bin_dir, site, run = installed
    samples = site / "yonosplat" / "assets" / "samples" / "scene"
    out = tmp_path / "recon"
    # Two views and a high opacity cut keep the preview render (the torch rasterizer on the CPU) quick.
    done = run(bin_dir / "yonosplat", "reconstruct", samples, "--out", out, "--views", "2", "--prune", "0.3",
               "--device", "cpu")
    assert done.returncode == 0, done.stderr[-3000:]
    for name in ("gaussians.ply", "transforms.json", "report.json"):
        assert (out / name).is_file(), name
    assert len(read_ply(out / "gaussians.ply").means) > 0


def test_make_data_says_what_the_blender_engine_needs_and_raycast_works(installed, tmp_path):
    from yonosplat.data import re10k

    bin_dir, _, run = installed
    done = run(bin_dir / "yonosplat", "make-data", "--engine", "blender", "--out", tmp_path / "blender", "--scenes", "1")
    assert done.returncode == 2, done.stderr[-3000:]
    assert "yonosplat_datagen is not importable" in done.stderr and "pip install ./datagen" in done.stderr
    assert "--engine raycast needs neither" in done.stderr
    assert not (tmp_path / "blender").exists()  # refused before any work

    out = tmp_path / "raycast"
    done = run(bin_dir / "yonosplat", "make-data", "--engine", "raycast", "--out", out, "--scenes", "1",
               "--frames", "4", "--size", "64")
    assert done.returncode == 0, done.stderr[-3000:]
    (chunk,) = (out / "re10k" / "train").glob("*.torch")
    assert re10k.record_from_example(re10k.read_chunk(chunk)[0]).num_frames == 4


def test_demo_reconstructs_the_samples_and_leaves_blender_to_the_addon(installed, tmp_path):
    bin_dir, _, run = installed
    out = tmp_path / "demo"
    done = run(bin_dir / "yonosplat", "demo", "--out", out, "--device", "cpu")
    assert done.returncode == 0, done.stderr[-3000:]
    assert (out / "gaussians.ply").is_file() and not (out / "scene.blend").exists()
    hint = [line for line in done.stdout.splitlines() if "tools/blender_demo.py" in line]
    assert len(hint) == 1 and "tools/setup.sh" in hint[0], done.stdout


# The backend neither imports the add-on, nor names its module, nor builds a path to it.
FORBIDDEN = {
    "the add-on's module name": re.compile(r"\byonosplat_addon\b"),
    "a path to the add-on": re.compile(r"yonosplat_addon\s*[/\\]|[/\\]\s*[\"']?yonosplat_addon"),
    "a path up from the package": re.compile(r"\.parents\["),
    "a change to sys.path": re.compile(r"\bsys\.path\b"),
}


def test_backend_sources_never_reach_into_the_addon():
    problems = []
    for path in sorted(BACKEND_PACKAGE.rglob("*.py")):
        for number, line in enumerate(path.read_text().splitlines(), 1):
            for what, pattern in FORBIDDEN.items():
                if pattern.search(line):
                    problems.append(f"{path.relative_to(REPO_ROOT)}:{number}: {what}: {line.strip()}")
    assert not problems, "\n".join(problems)


def test_the_data_generator_needs_only_bpy_numpy_the_backend_and_the_standard_library():
    # mathutils: bpy's; yonosplat: only its numpy-only core (tests/test_architecture.py checks which part)
    allowed = {"bpy", "mathutils", "numpy", "yonosplat", "yonosplat_datagen"} | set(sys.stdlib_module_names)
    imported = set()
    for path in (REPO_ROOT / "datagen" / "yonosplat_datagen").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                imported |= {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                imported.add(node.module.split(".")[0])
    assert imported and imported <= allowed, imported - allowed
