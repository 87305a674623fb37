#!/usr/bin/env bash
# The test command. Starts nothing itself: tests that need Redis or an S3 server start
# their own on free loopback ports (see tests/conftest.py).
set -euo pipefail
cd "$(dirname "$0")/.."
export RAY_AUTH_MODE=disabled
exec .venv/bin/python -m pytest "$@"
