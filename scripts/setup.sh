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

# A real S3 server for the storage tests (tests/conftest.py, real_s3_server): MinIO, built
# from its Go module at the version deploy/minio.Dockerfile deploys (the tests race its
# conditional writes), into a cache outside the work tree, so a fresh clone on this
# machine (CI) reuses it. Skipped when built (a `module` file beside the binary names
# what it was built from). First build on this 2-core machine, shared with other work
# (load 5-20): 10.5 min (470 CPU-s). Without Go, or if the build fails, those tests are
# skipped (they say why) and the rest run on moto.
S3_SERVERS_CACHE="${INDOORNAV_CACHE:-$HOME/.cache/indoornav}/s3-servers"
for server in "minio github.com/minio/minio@v0.0.0-20260212201848-7aac2a2c5b7c"; do
  read -r name module <<<"$server"
  dir="$S3_SERVERS_CACHE/$name"
  if [ -x "$dir/$name" ] && [ "$(cat "$dir/module" 2>/dev/null)" = "$module" ]; then
    continue
  fi
  if ! command -v go >/dev/null; then
    echo "setup: go not found: the storage tests skip $name (install Go to build it)" >&2
    continue
  fi
  echo "setup: building $name for the storage tests ($module; minutes, once)" >&2
  start=$SECONDS
  if mkdir -p "$dir" && rm -f "$dir/module" "$dir/$name" \
     && GOBIN="$dir" CGO_ENABLED=0 nice -n 10 go install "$module"; then
    echo "$module" >"$dir/module"
    echo "setup: built $dir/$name in $((SECONDS - start)) s" >&2
  else
    echo "setup: building $name failed: the storage tests skip it" >&2
  fi
done
echo "setup: ok ($(.venv/bin/python -c 'import pycolmap, open3d; print("pycolmap", pycolmap.__version__, "open3d", open3d.__version__)'))" >&2
