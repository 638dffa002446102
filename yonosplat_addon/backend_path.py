"""Finding the backend and its dependencies from inside Blender, without importing torch.

The extension ships the backend source in ``<extension>/backend``; its heavy
dependencies (torch, ...) either come with the Python that runs Blender or are
installed by the preferences button into the extension's user folder
``site-packages``. Both folders are put on ``sys.path`` here. torch itself is only
imported when a reconstruction runs.
"""

from __future__ import annotations

import importlib.util
import os
import sys

# The extension's package name: ``bl_ext.<repo>.yonosplat`` when installed, or the
# sub-package itself when ``yonosplat_addon`` is imported directly (tests, demo).
ADDON_PACKAGE = __package__.rpartition(".")[0] or __package__
EXTENSION_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BUNDLED_BACKEND_DIR = os.path.join(EXTENSION_DIR, "backend")

# The project's one list of exact pins; tools/build_extension.py ships it in the zip.
PINS_FILE = os.path.join(EXTENSION_DIR, "tools", "requirements.txt")


def pinned(name: str, pins_file: str = PINS_FILE) -> str:
    """The exact requirement (``name==version``) that ``pins_file`` gives for the package ``name``."""
    with open(pins_file, encoding="utf-8") as handle:
        for line in handle:
            requirement = line.split("#", 1)[0].strip()
            if requirement.partition("==")[0].strip().lower() == name.lower():
                return requirement
    raise LookupError(f"{pins_file} pins no {name}; the extension is incomplete, install its zip again")


BACKEND_PROJECT = os.path.join(BUNDLED_BACKEND_DIR, "pyproject.toml")


def backend_requirement(distribution: str, project_file: str = BACKEND_PROJECT) -> str:
    """The backend's own requirement for ``distribution`` (e.g. "pillow>=10"), as its
    pyproject.toml states it: one place says what the code needs."""
    import re
    import tomllib

    with open(project_file, "rb") as handle:
        dependencies = tomllib.load(handle)["project"]["dependencies"]
    for requirement in dependencies:
        if re.split(r"[<>=!~ \[;]", requirement, maxsplit=1)[0].strip().lower() == distribution.lower():
            return requirement
    raise LookupError(f"{project_file} names no {distribution}; the extension is incomplete, install its zip again")


# Import name -> the pip requirement that provides it (what the backend needs at run time).
RUNTIME_REQUIREMENTS = {
    "torch": pinned("torch"),  # the CPU wheel's exact version: a looser spec would pull a CUDA build
    "safetensors": backend_requirement("safetensors"),
    "tqdm": backend_requirement("tqdm"),
    "cv2": backend_requirement("opencv-python-headless"),
    "PIL": backend_requirement("pillow"),
    "skimage": backend_requirement("scikit-image"),
}


def user_site_packages(create: bool = False) -> str | None:
    """The extension's private ``site-packages`` folder, or None outside an installed extension."""
    bpy = sys.modules.get("bpy")  # inside Blender it is always loaded; elsewhere do not start it
    if bpy is None:
        return None
    try:
        return bpy.utils.extension_path_user(ADDON_PACKAGE, path="site-packages", create=create)
    except Exception:  # not installed as an extension (e.g. imported from the repository)
        return None


def ensure_backend_importable() -> None:
    """Make ``import yonosplat`` and the user-installed dependencies work; imports nothing heavy."""
    site = user_site_packages()
    # Appended, not prepended: Blender's own numpy must win over any copy pip put there.
    if site and os.path.isdir(site) and site not in sys.path:
        sys.path.append(site)
    if importlib.util.find_spec("yonosplat") is None and os.path.isdir(BUNDLED_BACKEND_DIR):
        sys.path.insert(0, BUNDLED_BACKEND_DIR)
        importlib.invalidate_caches()


def missing_modules() -> list[str]:
    """Import names of run-time dependencies that are not installed (checked without importing them)."""
    missing = []
    for name in RUNTIME_REQUIREMENTS:
        try:
            if importlib.util.find_spec(name) is None:
                missing.append(name)
        except (ImportError, ValueError):
            missing.append(name)
    return missing


def missing_requirements() -> list[str]:
    """The pip requirements for what ``missing_modules`` reports."""
    return [RUNTIME_REQUIREMENTS[name] for name in missing_modules()]


def missing_modules_for_images() -> list[str]:
    """What reading images/videos in Blender's Python needs (the worker mode works without them)."""
    return [name for name in missing_modules() if name in ("cv2", "PIL")]
