#!/usr/bin/env bash
# Runs the test suite; sets up .venv first when it is missing or out of date, the
# bpy-only environments of the other tested Blender releases (tools/setup_blender.sh),
# and PlayCanvas splat-transform for the format tests (tools/setup_node.sh).
# YONOSPLAT_BLENDER_VERSIONS="4.5.18 5.0.1 5.3.0" (the default) chooses the releases;
# e.g. YONOSPLAT_BLENDER_VERSIONS="5.1.2 5.2.3" bash tools/test.sh tests/test_addon_releases.py tests/test_splats.py
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash tools/setup.sh --no-demo
export YONOSPLAT_BLENDER_VERSIONS="${YONOSPLAT_BLENDER_VERSIONS:-4.5.18 5.0.1 5.3.0}"
others=()
for version in $YONOSPLAT_BLENDER_VERSIONS; do
    [ "$version" = "5.0.1" ] || others+=("$version")  # 5.0.1 is .venv's own bpy
done
[ "${#others[@]}" -eq 0 ] || bash tools/setup_blender.sh "${others[@]}"
bash tools/setup_node.sh  # PlayCanvas splat-transform for the format tests
exec .venv/bin/python -m pytest tests "$@"
