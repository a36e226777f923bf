#!/usr/bin/env bash
# Installs everything the tests need on a fresh Debian machine, then runs them.
#   ./scripts/test.sh            # the whole suite
#   ./scripts/test.sh -k motion  # extra arguments go to pytest
set -euo pipefail
cd "$(dirname "$0")/.."

# Debian's Chromium drives the browser tests (Playwright uses it; it never downloads a browser).
if ! command -v chromium >/dev/null 2>&1; then
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq chromium >/dev/null
fi

[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# torch==2.13.0 (extra "train") resolves to the CPU wheel; the training tests use it.
.venv/bin/python -m pip install -q -e '.[test,train,foxglove]'

mkdir -p test-artifacts
exec .venv/bin/python -m pytest -q -ra "$@"
