#!/usr/bin/env bash
# Sets up whatever is missing for binpick on a fresh Debian/Ubuntu machine; does nothing when all is there.
# System library libusb-1.0-0 (open3d and pyrealsense2 load it), a virtualenv in .venv, the package and its
# dev tools. Safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${BINPICK_VENV:-.venv}
PY=${PYTHON:-python3}

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    echo "[bootstrap] installing system library libusb-1.0-0"
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

stamp="$VENV/.binpick-installed"
if [ ! -x "$VENV/bin/python" ]; then
    echo "[bootstrap] creating virtualenv $VENV"
    "$PY" -m venv "$VENV"
fi
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    echo "[bootstrap] installing packages into $VENV (first time takes a few minutes)"
    "$VENV/bin/python" -m pip install -q --upgrade pip
    # The CPU build of torch: pinned here for this kind of machine only. The package itself asks for a range,
    # so a user with a GPU keeps the CUDA build they installed.
    if ! "$VENV/bin/python" -c 'import torch' 2>/dev/null; then
        "$VENV/bin/python" -m pip install -q "torch==${BINPICK_TORCH:-2.13.0}"
    fi
    "$VENV/bin/python" -m pip install -q -e ".[dev]"
    touch "$stamp"
fi
