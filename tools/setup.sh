#!/usr/bin/env bash
# One-command set-up: creates .venv/ at the repository root with the pinned
# dependencies, installs the backend and the training-data generator (datagen/)
# editable, makes the add-on importable there, and runs the demo (backend, then Blender).
#   bash tools/setup.sh            # set up and run the demo (outputs under out/)
#   bash tools/setup.sh --no-demo  # set up only (used by tools/test.sh)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

PYTHON="${PYTHON:-python3.11}"
if ! command -v "$PYTHON" >/dev/null 2>&1; then
    echo "error: $PYTHON not found. YoNoSplat needs Python 3.11 (Blender 5.0's Python);" >&2
    echo "       install it or set PYTHON=/path/to/python3.11." >&2
    exit 1
fi

if [ ! -x .venv/bin/python ]; then
    echo "==> creating .venv with $("$PYTHON" --version)"
    "$PYTHON" -m venv .venv
fi

# The backend never looks for the add-on; this checkout's .venv can import
# yonosplat_addon (the tests, tools/blender_demo.py) through a path file.
SITE="$(.venv/bin/python -c 'import sysconfig; print(sysconfig.get_path("purelib"))')"
echo "$ROOT" > "$SITE/yonosplat-checkout.pth"

STAMP=.venv/.yonosplat-requirements
WANT="$(cat tools/requirements.txt backend/pyproject.toml datagen/pyproject.toml | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$STAMP" 2>/dev/null)" != "$WANT" ]; then
    echo "==> installing pinned dependencies (tools/requirements.txt)"
    .venv/bin/python -m pip install --quiet --upgrade pip
    .venv/bin/python -m pip install --quiet -r tools/requirements.txt
    # lpips only for its linear-head weights file; its own dependency on
    # torchvision would replace the CPU torch wheel, so no dependencies.
    .venv/bin/python -m pip install --quiet --no-deps lpips==0.1.4
    .venv/bin/python -m pip install --quiet --no-deps -e backend
    .venv/bin/python -m pip install --quiet --no-deps -e datagen
    # torch's version is the pin in tools/requirements.txt (the add-on's installer reads it there too).
    .venv/bin/python - "$(sed -n 's/^torch==\([^ #]*\).*/\1/p' tools/requirements.txt)" <<'PY'
import sys
import bpy, cv2, numpy, torch, safetensors, skimage, yonosplat, yonosplat_datagen
assert numpy.__version__.startswith("1.26"), numpy.__version__
assert sys.argv[1] and torch.__version__.split("+")[0] == sys.argv[1], (torch.__version__, sys.argv[1])
print("    torch", torch.__version__, "| bpy", bpy.app.version_string, "| numpy", numpy.__version__, "| cv2", cv2.__version__)
PY
    echo "$WANT" > "$STAMP"
fi

if [ "${1:-}" != "--no-demo" ]; then
    echo "==> running the demo"
    .venv/bin/yonosplat demo --out out/demo
    echo "==> the demo's Blender scene and Cycles render (the add-on, bpy as a module)"
    .venv/bin/python tools/blender_demo.py out/demo
fi
