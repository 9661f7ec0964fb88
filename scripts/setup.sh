#!/usr/bin/env bash
# Idempotent set-up: system package for Open3D, the virtual environment, pinned Python packages.
# Usage: bash scripts/setup.sh   (run by scripts/run.sh and scripts/test.sh)
#        bash scripts/setup.sh --ui   also the MLflow UI's browser test and screenshot tool:
#        Debian's chromium and the `ui` extra (Playwright, driving that Chromium: no download)
set -euo pipefail
cd "$(dirname "$0")/.."
UI=0
for a in "$@"; do
  case "$a" in
    --ui) UI=1 ;;
    *) echo "usage: bash scripts/setup.sh [--ui]" >&2; exit 2 ;;
  esac
done

# Open3D's wheel needs libusb-1.0.so.0 (Debian package libusb-1.0-0) to import.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  if command -v apt-get >/dev/null; then
    echo "[setup] installing libusb-1.0-0 (needed by Open3D)"
    $SUDO apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || {
      $SUDO apt-get update -q >/dev/null && $SUDO apt-get install -y -q libusb-1.0-0 >/dev/null; }
  else
    echo "[setup] warning: cannot install libusb-1.0 (no apt-get); install it with your package manager" >&2
  fi
fi

# The CPU kernels (nbv/train_kernels.py, nbv/infer_kernels.py) are built with the system C++
# compiler on first use; without one the models fall back to slower pure-PyTorch paths.
if ! command -v "${CXX:-c++}" >/dev/null 2>&1; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  if command -v apt-get >/dev/null; then
    echo "[setup] installing g++ (builds the CPU kernels)"
    $SUDO apt-get install -y -q g++ >/dev/null 2>&1 || {
      $SUDO apt-get update -q >/dev/null && $SUDO apt-get install -y -q g++ >/dev/null; } || \
      echo "[setup] warning: cannot install g++; the pure-PyTorch fallbacks will be used" >&2
  else
    echo "[setup] warning: no C++ compiler and no apt-get; the pure-PyTorch fallbacks will be used" >&2
  fi
fi

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv with $($PY --version)"
  "$PY" -m venv .venv
fi
stamp=.venv/.nbv-installed
want=$(cat requirements.lock pyproject.toml | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[setup] installing pinned packages (requirements.lock; torch 2.13.0 CPU build)"
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -r requirements.lock
  .venv/bin/python -m pip install -q --no-deps --no-build-isolation -e .
  .venv/bin/python -c "import open3d, torch, snakemake, hydra, mlflow" >/dev/null
  echo "$want" > "$stamp"
fi

if [ "$UI" = 1 ]; then
  if ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    command -v apt-get >/dev/null || {
      echo "[setup] error: --ui needs Chromium; install it with your package manager" >&2; exit 1; }
    echo "[setup] installing chromium (the MLflow UI test's browser)"
    $SUDO apt-get install -y -q chromium >/dev/null 2>&1 || {
      $SUDO apt-get update -q >/dev/null && $SUDO apt-get install -y -q chromium >/dev/null; }
  fi
  if ! .venv/bin/python -c "import playwright.sync_api" >/dev/null 2>&1; then
    echo "[setup] installing the ui extra (Playwright; it drives the system Chromium)"
    .venv/bin/python -m pip install -q "$(sed -n 's/^ui = \["\(playwright[^"]*\)"\].*/\1/p' pyproject.toml)"
  fi
  .venv/bin/python -c "import playwright.sync_api" >/dev/null
fi
