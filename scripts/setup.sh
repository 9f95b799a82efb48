#!/usr/bin/env bash
# Set up everything the project needs on a fresh Debian 12 machine, idempotently:
#   1. Debian packages (shared libraries that bpy and open3d load; Python 3.11 if absent),
#   2. a virtual environment in .venv/ with every Python package pinned (requirements/lock.txt),
#   3. the project itself, editable, so `.venv/bin/quake` exists.
# Re-running is cheap: steps whose inputs did not change are skipped.
set -euo pipefail
cd "$(dirname "$0")/.."

DEBIAN_PACKAGES=(
  libusb-1.0-0                       # open3d fails to import without it
  libegl1 libegl-mesa0 libgl1 libglx0 libopengl0 libgl1-mesa-dri   # bpy: GL/EGL (EEVEE on llvmpipe)
  libx11-6 libxext6 libxi6 libxrender1 libxfixes3 libxxf86vm1 libxkbcommon0 libsm6 libice6  # bpy's X libs
  libfontconfig1 libfreetype6 libgomp1
  chromium fonts-dejavu-core          # quake hazard prints hazard.pdf with Debian's Chromium (through Playwright)
)

missing=()
for p in "${DEBIAN_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
PY="$(command -v python3.11 || true)"
if [ -z "$PY" ] && [ -x /usr/bin/python3.11 ]; then PY=/usr/bin/python3.11; fi
if [ -z "$PY" ]; then missing+=(python3.11 python3.11-venv); fi
# node + npm run the Khronos glTF Validator in the tests
if ! command -v node >/dev/null || ! command -v npm >/dev/null; then missing+=(nodejs npm); fi
if [ "${#missing[@]}" -gt 0 ]; then
  echo "setup: installing Debian packages: ${missing[*]}" >&2
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  PY="$(command -v python3.11 || echo /usr/bin/python3.11)"
fi

GLTF_VALIDATOR="gltf-validator@2.0.0-dev.3.10"
install_validator() {
  # pinned Khronos glTF Validator (npm) in .venv/node, used by the tests through QUAKE_GLTF_VALIDATOR_DIR
  if [ ! -f .venv/node/.installed ] || [ "$(cat .venv/node/.installed)" != "$GLTF_VALIDATOR" ]; then
    echo "setup: installing $GLTF_VALIDATOR into .venv/node" >&2
    npm install --silent --no-audit --no-fund --prefix .venv/node "$GLTF_VALIDATOR" >/dev/null
    echo "$GLTF_VALIDATOR" > .venv/node/.installed
  fi
}

install_player() {
  # the web player's JavaScript (three.js, Rapier), pinned by player/package-lock.json, into player/node_modules
  local want; want="$(sha256sum player/package-lock.json | cut -d' ' -f1)"
  if [ ! -f player/node_modules/.installed ] || [ "$(cat player/node_modules/.installed)" != "$want" ]; then
    echo "setup: installing the web player's packages (npm ci in player/)" >&2
    npm ci --silent --no-audit --no-fund --prefix player >/dev/null
    echo "$want" > player/node_modules/.installed
  fi
}

install_addon_wheels() {
  # the wheels the Blender extension bundles for this platform (scipy, trimesh, Pillow, matplotlib ...), pinned by
  # the lock file, cached in .venv/addon_wheels so that building the extension (and its tests) needs no network
  .venv/bin/python scripts/build_extension.py --fetch-only --platforms linux-x64 \
    || { echo "setup: could not fetch the extension's wheels" >&2; exit 1; }
}

stamp_now="$(cat requirements/lock.txt pyproject.toml | sha256sum | cut -d' ' -f1) $("$PY" -c 'import sys;print(sys.version.split()[0])')"
if [ -x .venv/bin/python ] && [ -f .venv/.setup-stamp ] && [ "$(cat .venv/.setup-stamp)" = "$stamp_now" ]; then
  install_validator
  install_player
  install_addon_wheels
  exit 0
fi
echo "setup: creating .venv with $("$PY" --version) (pinned packages, about a minute)" >&2
rm -rf .venv.partial
"$PY" -m venv .venv.partial
.venv.partial/bin/python -m pip install -q --disable-pip-version-check -r requirements/lock.txt
rm -rf .venv
mv .venv.partial .venv
# venv scripts carry absolute paths: fix the shebangs and activate after the move.
sed -i "s#$(pwd)/.venv.partial#$(pwd)/.venv#g" .venv/bin/* 2>/dev/null || true
.venv/bin/python -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
.venv/bin/python -c "import bpy, numpy, scipy, open3d, cv2, soundfile, distributed, playwright; import quake_addon" \
  || { echo "setup: the environment in .venv does not import; see the messages above" >&2; exit 1; }
echo "$stamp_now" > .venv/.setup-stamp
install_validator
install_player
install_addon_wheels
echo "setup: .venv ready" >&2
