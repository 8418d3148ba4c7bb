#!/usr/bin/env bash
# Install torchrl_mpc into ./.venv on a fresh machine (Python 3.11, CPU only).
# torch==2.13.0 (CPU) goes in first so that no later requirement pulls a multi-GB CUDA build;
# EGL/Mesa come from the system packages so MuJoCo renders headless (MUJOCO_GL=egl).
set -euo pipefail
cd "$(dirname "$0")/.."

if ! ldconfig -p 2>/dev/null | grep -q "libEGL_mesa.so"; then
  if command -v apt-get >/dev/null 2>&1; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    echo "installing EGL/Mesa for headless rendering (apt-get)"
    $SUDO apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 >/dev/null
  else
    echo "warning: no apt-get; install EGL (libEGL + Mesa) yourself for headless rendering" >&2
  fi
fi

PYTHON="${PYTHON:-python3}"
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q torch==2.13.0
.venv/bin/python -m pip install -q -e '.[test,wandb]'
echo "torchrl_mpc installed in $(pwd)/.venv"
