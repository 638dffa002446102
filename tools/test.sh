#!/usr/bin/env bash
# Runs the test suite; sets up .venv first when it is missing or out of date.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash tools/setup.sh --no-demo
exec .venv/bin/python -m pytest tests "$@"
