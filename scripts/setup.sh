#!/usr/bin/env bash
# Installs everything the project and its tests need on a fresh Debian machine:
# system packages (as root via apt-get), then a virtualenv in .venv with the pinned
# Python dependencies and the project itself (editable).
set -euo pipefail
cd "$(dirname "$0")/.."

# libusb-1.0-0: open3d links it; redis-server: the embedded queue and the tests;
# chromium: browser tests of the web pages.
DEBS=(libusb-1.0-0 redis-server chromium)
missing=()
for p in "${DEBS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  echo "setup: installing Debian packages: ${missing[*]}" >&2
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[dev]"

# The mobile web client: its pinned npm packages (web/package-lock.json), then its build
# into web/dist, which the gateway serves at /app/. Needs Node 20 and npm.
if ! command -v npm >/dev/null; then
  echo "setup: npm not found: install Node 20 and npm to build the mobile client (web/)" >&2
  exit 1
fi
(cd web && npm ci --no-audit --no-fund --loglevel=error && npm run --silent build)
echo "setup: ok ($(.venv/bin/python -c 'import pycolmap, open3d; print("pycolmap", pycolmap.__version__, "open3d", open3d.__version__)'))" >&2
