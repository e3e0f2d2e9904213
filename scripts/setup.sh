#!/usr/bin/env bash
# Installs everything ponymitsuba needs on a Debian/Ubuntu machine with Python >= 3.11:
# system libraries (libLLVM 19 for drjit's LLVM backend, the GL/X11/font
# libraries pymeshlab's wheel links; Debian's chromium, optional, for the viewer's headless browser test), a
# virtual environment in .venv, torch
# pinned to the CPU build 2.13.0, and the package itself (editable) with its
# test extras (pytest, and ruff for `make lint`). Idempotent: a second run only checks.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
VENV=${VENV:-.venv}
APT_PACKAGES=(libllvm19 libgl1 libopengl0 libx11-6 libfontconfig1 libfreetype6)
# Optional: a failed install only warns (tests/test_viewer.py then skips its browser test).
OPTIONAL_APT_PACKAGES=(chromium)

missing=()
for pkg in "${APT_PACKAGES[@]}"; do
    dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
    echo "setup: installing system packages: ${missing[*]}"
    SUDO=""
    [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    export DEBIAN_FRONTEND=noninteractive
    $SUDO apt-get install -y --no-install-recommends "${missing[@]}" \
        || { $SUDO apt-get update && $SUDO apt-get install -y --no-install-recommends "${missing[@]}"; }
fi
optional=()
for pkg in "${OPTIONAL_APT_PACKAGES[@]}"; do
    dpkg -s "$pkg" >/dev/null 2>&1 || optional+=("$pkg")
done
if [ ${#optional[@]} -gt 0 ]; then
    echo "setup: installing optional system packages: ${optional[*]}"
    SUDO=""
    [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    export DEBIAN_FRONTEND=noninteractive
    $SUDO apt-get install -y --no-install-recommends "${optional[@]}" \
        || { $SUDO apt-get update && $SUDO apt-get install -y --no-install-recommends "${optional[@]}"; } \
        || echo "setup: warning: could not install ${optional[*]} (the viewer's browser test will be skipped)"
fi

if [ ! -x "$VENV/bin/python" ]; then
    echo "setup: creating $VENV"
    "$PYTHON" -m venv "$VENV"
fi
PIP="$VENV/bin/python -m pip"
$PIP install --quiet --disable-pip-version-check --upgrade pip
# torch first and pinned: any other version or range pulls a multi-GB CUDA build.
$PIP install --quiet --disable-pip-version-check "torch==2.13.0"
$PIP install --quiet --disable-pip-version-check -e ".[test]"
echo "setup: done ($("$VENV/bin/python" -c 'import mitsuba, drjit, torch; print("mitsuba", mitsuba.__version__, "drjit", drjit.__version__, "torch", torch.__version__)'))"
