#!/usr/bin/env bash
# Small environments with one bpy wheel each, for testing the add-on on several
# Blender releases: .venv-blender/<version>/ holds bpy==<version> and nothing else,
# as a Blender without torch would. The add-on's reconstructions there go through
# the worker backend from .venv (set up by tools/setup.sh).
#   bash tools/setup_blender.sh 4.5.18 5.3.0     # the releases .ci/run tests besides .venv's 5.0.1
#   bash tools/setup_blender.sh 5.1.2 5.2.3      # the other 5.x releases, on demand
# Blender's Python is 3.11 up to 5.0 and 3.13 from 5.1; PYTHON311 / PYTHON313 name
# the interpreters if python3.11 / python3.13 are not on PATH (pyenv is asked too).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

find_python() {  # find_python 3.13 -> the path of a Python 3.13, or nothing
    local minor="$1" var="PYTHON${1/./}" candidate
    for candidate in "${!var:-}" "python$minor" "$(pyenv prefix "$minor" 2>/dev/null | head -n1)/bin/python$minor"; do
        [ -n "$candidate" ] || continue
        if command -v "$candidate" >/dev/null 2>&1 && "$candidate" -c "import sys; assert sys.version_info[:2] == tuple(map(int, '$minor'.split('.')))" 2>/dev/null; then
            command -v "$candidate"
            return 0
        fi
    done
    # pyenv may only know a patch release (3.13.0), not the bare minor version.
    candidate="$(pyenv prefix "$(pyenv versions --bare 2>/dev/null | grep -E "^$minor\.[0-9]+$" | tail -n1)" 2>/dev/null || true)"
    if [ -n "$candidate" ] && [ -x "$candidate/bin/python$minor" ]; then
        echo "$candidate/bin/python$minor"
        return 0
    fi
    return 1
}

[ "$#" -gt 0 ] || { echo "usage: $0 BPY_VERSION [BPY_VERSION ...]   (e.g. 4.5.18 5.3.0)" >&2; exit 2; }
for version in "$@"; do
    case "$version" in
        4.*|5.0.*) minor=3.11 ;;
        5.*) minor=3.13 ;;
        *) echo "error: bpy $version: only Blender 4.5 and 5.x are supported" >&2; exit 2 ;;
    esac
    env=".venv-blender/$version"
    if [ -x "$env/bin/python" ] && "$env/bin/python" -c "import importlib.metadata as m, sys; sys.exit(m.version('bpy') != '$version')" 2>/dev/null; then
        continue
    fi
    python="$(find_python "$minor")" || {
        echo "error: bpy $version needs Python $minor (Blender's own Python for that release), and none was found;" >&2
        echo "       install it (e.g. 'pyenv install $minor') or set PYTHON${minor/./}=/path/to/python$minor." >&2
        exit 1
    }
    echo "==> .venv-blender/$version: bpy==$version on $("$python" --version)"
    rm -rf "$env"
    "$python" -m venv "$env"
    "$env/bin/python" -m pip install --quiet --upgrade pip
    "$env/bin/python" -m pip install --quiet "bpy==$version"
    "$env/bin/python" -c "import bpy; print('    bpy', bpy.app.version_string)"
done
