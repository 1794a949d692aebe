#!/usr/bin/env bash
# CPU Vulkan for Collab-Sim's renderer (SAPIEN 3.0.3), called by `make setup`.
#
# SAPIEN renders through Vulkan. On a machine without a GPU Vulkan driver we use Mesa's software rasteriser
# lavapipe. Debian bookworm ships Mesa 22.3, whose lavapipe SAPIEN 3.0.3 rejects; bookworm-backports ships
# Mesa 25, which it accepts. This script downloads that one package (`mesa-vulkan-drivers`) with a private apt
# configuration under third_party/apt (own sources list, lists, cache and an empty dpkg status, so the
# machine's apt state is never touched), unpacks it with `dpkg-deb -x` into third_party/mesa, and writes an
# ICD file third_party/mesa/lvp_icd.json with an absolute library path.
# `collabvla.sim.vulkan` points VK_ICD_FILENAMES at that file before SAPIEN is imported.
#
# The mirror is the machine's own Debian mirror, read from /etc/apt/sources.list(.d): no host name is written
# into the repository. Idempotent: when the ICD file and its library exist, it returns at once.
#
# Skipped when: a GPU Vulkan ICD is installed (e.g. NVIDIA's), VK_ICD_FILENAMES is already set by the user,
# or COLLABVLA_SKIP_VULKAN=1.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
TP="$ROOT/third_party"
MESA="$TP/mesa"
APTDIR="$TP/apt"
ICD="$MESA/lvp_icd.json"
LIB="$MESA/usr/lib/x86_64-linux-gnu/libvulkan_lvp.so"

say() { echo "setup_vulkan: $*"; }

if [[ "${COLLABVLA_SKIP_VULKAN:-0}" == "1" ]]; then
  say "COLLABVLA_SKIP_VULKAN=1, skipping"; exit 0
fi
if [[ -n "${VK_ICD_FILENAMES:-}" ]]; then
  say "VK_ICD_FILENAMES is set ($VK_ICD_FILENAMES), using it"; exit 0
fi
for d in /usr/share/vulkan/icd.d /etc/vulkan/icd.d /usr/local/share/vulkan/icd.d; do
  if compgen -G "$d/nvidia*.json" >/dev/null; then
    say "GPU Vulkan driver found ($d), nothing to do"; exit 0
  fi
done
if [[ -f "$ICD" && -f "$LIB" ]] && grep -qF "\"$LIB\"" "$ICD"; then
  say "lavapipe already set up: $ICD"; exit 0
fi

if [[ "$(uname -m)" != "x86_64" ]]; then
  say "error: the lavapipe fetch supports x86_64 Debian only (found $(uname -m)); install a Vulkan driver" >&2
  say "or set VK_ICD_FILENAMES to one (COLLABVLA_SKIP_VULKAN=1 skips this step)" >&2
  exit 1
fi
# shellcheck disable=SC1091
. /etc/os-release
if [[ "${ID:-}" != "debian" || -z "${VERSION_CODENAME:-}" ]] || ! command -v apt-get >/dev/null \
   || ! command -v dpkg-deb >/dev/null; then
  say "error: no GPU Vulkan driver and this is not Debian with apt-get/dpkg-deb (ID=${ID:-?})." >&2
  say "Install Mesa >= 25 lavapipe (mesa-vulkan-drivers) or a GPU driver, or set VK_ICD_FILENAMES;" >&2
  say "COLLABVLA_SKIP_VULKAN=1 skips this step (rendering will then fail)." >&2
  exit 1
fi
CODENAME="$VERSION_CODENAME"

# The machine's Debian mirror: the URI that serves the plain "$CODENAME" suite (not -security), from deb822
# (*.sources) or one-line (*.list) files.
find_mirror() {
  local f
  for f in /etc/apt/sources.list.d/*.sources; do
    [[ -f "$f" ]] || continue
    awk -v cn="$CODENAME" '
      function flush() { if (uri != "" && hit) { print uri; found = 1; exit } uri = ""; hit = 0 }
      /^[[:space:]]*$/ { flush(); next }
      /^URIs:/ { uri = $2 }
      /^Suites:/ { for (i = 2; i <= NF; i++) if ($i == cn) hit = 1 }
      END { if (!found) flush() }' "$f"
  done
  for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
    [[ -f "$f" ]] || continue
    awk -v cn="$CODENAME" '$1 == "deb" {
        j = 2; if ($2 ~ /^\[/) { while ($j !~ /\]$/) j++; j++ }
        if ($(j + 1) == cn) print $j }' "$f"
  done
}
MIRROR="$(find_mirror | head -n 1)"
if [[ -z "$MIRROR" ]]; then
  say "error: no Debian mirror serving '$CODENAME' found in /etc/apt/sources.list(.d)" >&2; exit 1
fi
KEYRING=/usr/share/keyrings/debian-archive-keyring.gpg
if [[ ! -f "$KEYRING" ]]; then
  say "error: $KEYRING missing (package debian-archive-keyring)" >&2; exit 1
fi

say "fetching Mesa lavapipe from $CODENAME-backports (the machine's own mirror)"
mkdir -p "$APTDIR/etc/sources.list.d" "$APTDIR/etc/preferences.d" "$APTDIR/lists/partial" \
         "$APTDIR/cache/archives/partial" "$APTDIR/debs"
: > "$APTDIR/status"
cat > "$APTDIR/etc/sources.list.d/backports.sources" <<EOF
Types: deb
URIs: $MIRROR
Suites: $CODENAME-backports
Components: main
Signed-By: $KEYRING
EOF
APT_OPTS=(
  -o "Dir::Etc::SourceList=/dev/null"
  -o "Dir::Etc::SourceParts=$APTDIR/etc/sources.list.d"
  -o "Dir::Etc::PreferencesParts=$APTDIR/etc/preferences.d"
  -o "Dir::State=$APTDIR"
  -o "Dir::State::Lists=$APTDIR/lists"
  -o "Dir::State::status=$APTDIR/status"
  -o "Dir::Cache=$APTDIR/cache"
  -o "Debug::NoLocking=1"
  -o "APT::Sandbox::User=$(id -un)"
  -qq
)
apt-get "${APT_OPTS[@]}" update
VERSION="$(apt-cache "${APT_OPTS[@]}" policy mesa-vulkan-drivers | awk '/Candidate:/ { print $2 }')"
case "$VERSION" in
  2[5-9].*|[3-9][0-9].*) ;;
  *) say "error: $CODENAME-backports offers mesa-vulkan-drivers '${VERSION:-none}', need >= 25" >&2; exit 1 ;;
esac
rm -f "$APTDIR/debs/"*.deb
(cd "$APTDIR/debs" && apt-get "${APT_OPTS[@]}" download "mesa-vulkan-drivers=$VERSION")
DEB="$(ls "$APTDIR/debs/"mesa-vulkan-drivers_*.deb)"

# Unpack into a temp folder, then move into place, so an interrupted run never leaves a half-built third_party/mesa.
TMP="$(mktemp -d "$TP/mesa.tmp.XXXXXX")"
trap 'rm -rf "$TMP"' EXIT
dpkg-deb -x "$DEB" "$TMP"
if [[ ! -f "$TMP/usr/lib/x86_64-linux-gnu/libvulkan_lvp.so" ]]; then
  say "error: $DEB has no libvulkan_lvp.so" >&2; exit 1
fi
API="$(sed -n 's/.*"api_version": *"\([^"]*\)".*/\1/p' "$TMP/usr/share/vulkan/icd.d/lvp_icd.json")"
cat > "$TMP/lvp_icd.json" <<EOF
{
    "file_format_version": "1.0.0",
    "ICD": {
        "library_path": "$LIB",
        "api_version": "${API:-1.3.0}"
    }
}
EOF
echo "$VERSION" > "$TMP/VERSION"
rm -rf "$MESA"
mv "$TMP" "$MESA"
trap - EXIT
rm -f "$APTDIR/debs/"*.deb
if missing="$(ldd "$LIB" | grep 'not found')"; then
  say "warning: libraries lavapipe needs are missing on this machine:" >&2
  echo "$missing" >&2
fi
say "lavapipe (Mesa $VERSION) ready: $ICD"
