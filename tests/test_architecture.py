"""The layering of docs/architecture.md, checked on the source: each maths helper is
defined once, the core depends on nothing above it, the backend never reaches bpy."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BACKEND = ROOT / "backend" / "yonosplat"
ADDON = ROOT / "yonosplat_addon"


def sources(*folders: Path) -> dict[Path, str]:
    return {path: path.read_text() for folder in folders for path in sorted(folder.rglob("*.py"))}


def imported_modules(path: Path, text: str) -> set[str]:
    """Absolute names of every module ``path`` imports (relative imports resolved)."""
    package = ".".join(path.relative_to(ROOT / "backend").with_suffix("").parts[:-1]) if BACKEND in path.parents \
        else ""
    names = set()
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parent + ([base] if base else []))
            names.add(base)
    return names


@pytest.mark.parametrize("pattern", [
    r"def quat_to_matrix\b", r"def matrix_to_quat\b", r"def build_covariance\b", r"def invert_rigid\b",
    r"def sh_basis\b", r"def evaluate_sh\b", r"def rotate_sh\b", r"def resolve_device\b", r"def parse_dtype\b",
    r"def psnr\b", r"def to_uint8\b", r"def check_rigid\b", r"def rotation_angle\b", r"^SH_C0\s*=", r"diag\(\[1(\.0)?, -1(\.0)?, -1(\.0)?, 1(\.0)?\]\)",
])
def test_each_helper_is_defined_once(pattern):
    where = [f"{path.relative_to(ROOT)}:{text[:match.start()].count(chr(10)) + 1}"
             for path, text in sources(BACKEND, ADDON).items()
             for match in re.finditer(pattern, text, flags=re.MULTILINE)]
    assert len(where) == 1, f"{pattern} is defined {len(where)} times: {where}"


def test_the_core_depends_only_on_the_errors_module():
    for path, text in sources(BACKEND / "core").items():
        internal = {name for name in imported_modules(path, text) if name.startswith("yonosplat")}
        assert internal <= {"yonosplat.core", "yonosplat.errors"} | {n for n in internal if n.startswith("yonosplat.core.")}, \
            f"{path.relative_to(ROOT)} imports {sorted(internal)}"
        assert "bpy" not in imported_modules(path, text)


def test_the_backend_never_imports_bpy_or_the_addon():
    for path, text in sources(BACKEND).items():
        modules = imported_modules(path, text)
        bad = {m for m in modules if m.split(".")[0] in ("bpy", "yonosplat_addon", "yonosplat_datagen")}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_file_formats_and_the_worker_client_import_no_torch_at_module_level():
    for folder in (BACKEND / "io", BACKEND / "core"):
        for path, text in sources(folder).items():
            top_level = [node for node in ast.parse(text).body if isinstance(node, (ast.Import, ast.ImportFrom))]
            names = {alias.name for node in top_level for alias in node.names} | \
                    {node.module or "" for node in top_level if isinstance(node, ast.ImportFrom)}
            assert "torch" not in names, f"{path.relative_to(ROOT)} imports torch at module level"
