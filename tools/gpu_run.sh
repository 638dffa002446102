#!/usr/bin/env bash
# One prepared GPU run (issue 30): the CUDA tests, the paper's timing and the default model
# trained on a GPU, everything written to $OUT; see docs/gpu_run.md and tools/gpu_run.py.
#   OUT=DIR bash tools/gpu_run.sh              # on one H100/H200 with 16 cores: within 9 minutes
#   OUT=DIR bash tools/gpu_run.sh --dry-run    # every step on the CPU at toy sizes (tests/test_gpu_run.py)
# The backend comes from this checkout (PYTHONPATH); nothing is installed into the Python.
# Python: $GPU_RUN_PYTHON, else the checkout's .venv for a dry run, else python3.
set -uo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${GPU_RUN_PYTHON:-}"
if [ -z "$PY" ]; then
    PY=python3
    for arg in "$@"; do
        if [ "$arg" = "--dry-run" ] && [ -x .venv/bin/python ]; then PY=.venv/bin/python; fi
    done
fi
exec "$PY" tools/gpu_run.py "$@"
