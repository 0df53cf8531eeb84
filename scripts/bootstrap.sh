#!/usr/bin/env bash
# Sets up whatever is missing for binpick on a fresh Debian/Ubuntu machine; does nothing when all is there.
# System library libusb-1.0-0 (open3d and pyrealsense2 load it), a virtualenv in .venv, the package and its
# dev tools. Safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${BINPICK_VENV:-.venv}
# Python 3.10-3.12 (3.11 first: the CPU torch wheel of this kind of machine is built for it).
if [ -z "${PYTHON:-}" ]; then
    for c in python3.11 python3.12 python3.10 python3; do
        if command -v "$c" >/dev/null 2>&1 && "$c" -c 'import sys; sys.exit(not (3, 10) <= sys.version_info[:2] <= (3, 12))' 2>/dev/null; then
            PYTHON=$c; break
        fi
    done
fi
PY=${PYTHON:?"no Python 3.10-3.12 found: install one (e.g. apt-get install python3.11 python3.11-venv)"}

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    echo "[bootstrap] installing system library libusb-1.0-0"
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

stamp="$VENV/.binpick-installed"
pip_install() {  # quiet unless it fails; then the log's tail says why
    if ! "$VENV/bin/python" -m pip install -q "$@" >"$VENV/pip.log" 2>&1; then
        echo "[bootstrap] pip install $* failed:" >&2; tail -n 30 "$VENV/pip.log" >&2; exit 1
    fi
}
if [ ! -x "$VENV/bin/python" ]; then
    echo "[bootstrap] creating virtualenv $VENV"
    "$PY" -m venv "$VENV"
fi
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    echo "[bootstrap] installing packages into $VENV (first time takes a few minutes)"
    pip_install --upgrade pip
    # The CPU build of torch: pinned here for this kind of machine only. The package itself asks for a range,
    # so a user with a GPU keeps the CUDA build they installed.
    if ! "$VENV/bin/python" -c 'import torch' 2>/dev/null; then
        pip_install "torch==${BINPICK_TORCH:-2.13.0}"
    fi
    pip_install -e ".[dev]"
    touch "$stamp"
fi
