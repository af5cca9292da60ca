#!/usr/bin/env bash
# Install clap_lightning with everything the quickstart and the tests need, on a machine without a GPU.
# On a GPU machine install your CUDA torch first and then `pip install -e ".[sim,serve,wandb,lerobot,test]"`.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}

# Offscreen rendering for the LIBERO simulator without a GPU: Mesa's EGL (llvmpipe) and OSMesa.
if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
  missing=()
  for pkg in libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libosmesa6; do
    dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  fi
  # A headless Chromium and a font for the test that looks at show-data's page (tests/data/test_show.py); optional:
  # without them that test skips.
  if ! command -v chromium >/dev/null 2>&1; then
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium fonts-dejavu-core >/dev/null; } ||
      echo "install.sh: no chromium package here; tests/data/test_show.py will skip"
  fi
fi

# A CPU build of torch first, so that nothing below resolves a multi-GB CUDA build.
"$PYTHON" -m pip install -q "torch==2.13.0"
# The simulator's reference stack pins numpy 1.26, and pyarrow 20+ needs numpy 2 (its metadata does not say so).
"$PYTHON" -m pip install -q -e ".[sim,serve,wandb,lerobot,test]" "pyarrow>=17,<20"
