"""Zip the repository as a Blender extension that "Install from Disk" accepts.

    .venv/bin/python tools/build_extension.py                 # -> out/yonosplat-<version>.zip
    .venv/bin/python tools/build_extension.py --out my.zip

The zip holds the manifest at its top level, the add-on (``__init__.py``,
``yonosplat_addon/``) and the backend source (``backend/``), and leaves out
development material: .venv, out, .git, caches, tests, benchmarks, the training-data
generator (datagen/), hidden files. It is written under a temporary name and renamed into place.
"""

from __future__ import annotations

import argparse
import fnmatch
import os
import sys
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# Top-level entries never shipped, and name patterns skipped at any depth.
EXCLUDED_TOP = {".venv", "out", ".git", ".ci", "tests", "benchmarks", "datagen", "runs", ".gl", ".whl", ".github",
                "shared"}
EXCLUDED_NAMES = [".*", "__pycache__", ".pytest_cache", "*.egg-info", "*.pyc", "*.pyo", "*.blend1", ".DS_Store", ".*.tmp"]


def is_excluded(relative: Path) -> bool:
    if relative.parts and relative.parts[0] in EXCLUDED_TOP:
        return True
    return any(fnmatch.fnmatch(part, pattern) for part in relative.parts for pattern in EXCLUDED_NAMES)


def extension_files(root: Path = ROOT) -> list[Path]:
    """Paths (relative to root) that go into the zip, sorted."""
    files = []
    for folder, dirnames, filenames in os.walk(root):
        rel_folder = Path(folder).relative_to(root)
        dirnames[:] = sorted(d for d in dirnames if not is_excluded(rel_folder / d))
        for name in sorted(filenames):
            rel = rel_folder / name
            if not is_excluded(rel) and not (Path(folder) / name).is_symlink():
                files.append(rel)
    return files


def build(out: Path | None = None, root: Path = ROOT) -> Path:
    manifest = tomllib.loads((root / "blender_manifest.toml").read_text())
    out = Path(out) if out else root / "out" / f"{manifest['id']}-{manifest['version']}.zip"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as archive:
            for rel in extension_files(root):
                archive.write(root / rel, rel.as_posix())
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="zip to write (default: out/<id>-<version>.zip)")
    args = parser.parse_args(argv)
    try:
        path = build(args.out)
    except OSError as exc:
        print(f"build_extension: error: {exc}", file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
