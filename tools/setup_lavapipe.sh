#!/usr/bin/env bash
# A software Vulkan device (Mesa's lavapipe) for splat-transform's GPU-only filters
# (--filter-floaters, --filter-cluster, --decimate), in .node/lavapipe/ at the repository root.
# benchmarks/bench_filters.py uses it when no GPU is there. Debian 12's own lavapipe (Mesa 22.3)
# lacks the shaderUniform*ArrayDynamicIndexing features that splat-transform's WebGPU (Dawn)
# requires, so Mesa 25 comes from bookworm-backports: downloaded with a private package list and
# unpacked into .node/lavapipe, the machine's own Mesa and package sources left as they are.
# Needs Debian 12 (apt-get) and the Vulkan loader, libvulkan1, which it installs when missing.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DEST="$ROOT/.node/lavapipe"
MESA="25.0.7-2~bpo12+1"
if [ -f "$DEST/lvp.json" ] && [ "$(cat "$DEST/.version" 2>/dev/null)" = "$MESA" ]; then
    exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
    echo "error: apt-get is missing; set VK_ICD_FILENAMES to a Vulkan driver instead" >&2
    exit 1
fi
if ! ldconfig -p | grep -q 'libvulkan\.so\.1 '; then
    apt-get install -y -qq --no-install-recommends libvulkan1
fi
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
mkdir -p "$WORK/lists/partial" "$WORK/debs"
# The machine's own Debian mirror (the first main archive its apt sources name), its backports suite.
MIRROR="$(sed -n 's/^URIs: *\([^ ]*\/debian\)$/\1/p' /etc/apt/sources.list.d/*.sources 2>/dev/null | head -n 1)"
[ -n "$MIRROR" ] || MIRROR="$(awk '$1 == "deb" && $2 ~ /\/debian$/ {print $2; exit}' /etc/apt/sources.list 2>/dev/null)"
if [ -z "$MIRROR" ]; then
    echo "error: no Debian mirror found in /etc/apt; set VK_ICD_FILENAMES to a Vulkan driver instead" >&2
    exit 1
fi
echo "deb [signed-by=/usr/share/keyrings/debian-archive-keyring.gpg] $MIRROR bookworm-backports main" \
    > "$WORK/sources.list"
APT=(-o "Dir::Etc::SourceList=$WORK/sources.list" -o "Dir::Etc::SourceParts=-" -o "Dir::State::Lists=$WORK/lists"
     -o "Dir::Cache=$WORK/cache" -o "APT::Sandbox::User=root")
mkdir -p "$WORK/cache/archives/partial"
apt-get "${APT[@]}" update -qq
cd "$WORK/debs"
apt-get "${APT[@]}" download -qq "mesa-vulkan-drivers=$MESA" "mesa-libgallium=$MESA" libdrm2 libdrm-amdgpu1 \
    libdrm-intel1
rm -rf "$DEST"
mkdir -p "$DEST"
for deb in ./*.deb; do dpkg -x "$deb" "$DEST/root"; done
LIB="$DEST/root/usr/lib/x86_64-linux-gnu"
sed "s#\"library_path\": \"[^\"]*\"#\"library_path\": \"$LIB/libvulkan_lvp.so\"#" \
    "$DEST/root/usr/share/vulkan/icd.d/lvp_icd.json" > "$DEST/lvp.json"
echo "$LIB" > "$DEST/library_path"
echo "$MESA" > "$DEST/.version"
echo "==> .node/lavapipe: Mesa $MESA lavapipe ($DEST/lvp.json)"
