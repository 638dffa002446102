"""The extension zip and its manifest (no Blender needed; installing it is tested in
test_addon_blender.py)."""

from __future__ import annotations

import ast
import subprocess
import sys
import tomllib
import zipfile

from conftest import DEFAULT_BLENDER_VERSIONS


def test_manifest_fields(repo_root):
    manifest = tomllib.loads((repo_root / "blender_manifest.toml").read_text())
    assert manifest["schema_version"] == "1.0.0"
    assert manifest["id"] == "yonosplat"
    assert manifest["type"] == "add-on"
    # The oldest release the add-on's tests run on, no older.
    oldest = min(tuple(int(p) for p in v.split(".")) for v in DEFAULT_BLENDER_VERSIONS)
    assert tuple(int(p) for p in manifest["blender_version_min"].split(".")) == (*oldest[:2], 0)
    assert set(manifest["permissions"]) == {"files", "network"}
    for reason in manifest["permissions"].values():
        assert reason and not reason.endswith(".")  # Blender rejects reasons ending in a period
    assert manifest["license"] and all(lic.startswith("SPDX:") for lic in manifest["license"])
    assert {"/tests/", "/datagen/"} <= set(manifest["build"]["paths_exclude_pattern"])


def test_zip_holds_the_extension_and_no_development_files(extension_zip):
    names = zipfile.ZipFile(extension_zip).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names
    assert "yonosplat_addon/__init__.py" in names and "yonosplat_addon/splats/__init__.py" in names
    assert "backend/yonosplat/__init__.py" in names and "backend/yonosplat/io/atomic.py" in names
    top = {name.split("/")[0] for name in names}
    assert not top & {".venv", "out", ".git", "tests", "benchmarks", ".ci", "datagen"}, top
    assert not [n for n in names if "datagen" in n]  # the Blender-only data generator is not shipped
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc") or "/." in "/" + n]
    assert not list(extension_zip.parent.glob(".*.tmp"))  # written under a temporary name


def test_build_command_line(tmp_path, repo_root):
    out = tmp_path / "sub" / "ext.zip"
    result = subprocess.run([sys.executable, str(repo_root / "tools" / "build_extension.py"), "--out", str(out)],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == str(out) and zipfile.is_zipfile(out)


def test_entry_point_imports_the_addon_relatively(repo_root):
    # Installed, the package is bl_ext.<repo>.yonosplat: an absolute import would break.
    tree = ast.parse((repo_root / "__init__.py").read_text())
    imports = [node for node in ast.walk(tree) if isinstance(node, (ast.Import, ast.ImportFrom))]
    assert imports and all(isinstance(node, ast.ImportFrom) and node.level == 1 for node in imports)


def test_addon_import_needs_neither_bpy_nor_torch(repo_root):
    code = ("import sys, yonosplat_addon, yonosplat_addon.camera_convert, yonosplat_addon.runner; "
            "print('bpy' in sys.modules, 'torch' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(repo_root))
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["False", "False"]
