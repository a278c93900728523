#!/usr/bin/env bash
# Set up this machine for planted: system GL libraries (headless EGL), then a venv with the package.
set -euo pipefail
cd "$(dirname "$0")/.."
if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
  # libGL + EGL + Mesa's software rasteriser for offscreen moderngl; ffmpeg-free, all from Debian.
  if ! dpkg -s libegl1 libgl1 libgl1-mesa-dri >/dev/null 2>&1; then
    apt-get update -qq && apt-get install -y -qq --no-install-recommends libegl1 libgl1 libgl1-mesa-dri
  fi
fi
python3 -m venv .venv
.venv/bin/pip install -q --upgrade pip
.venv/bin/pip install -q -e '.[test]'
# Compile the numba kernels now (nodes/_assembly.py, kinematics/_retract.py, kinematics/_ik.py:
# about 25 s of CPU on a 2-core machine, most of it the compiled terms), cached in __pycache__
# beside them, so that the first run or test loads them (~0.3 s) instead of compiling before
# its first frame (docs/speed.md).
.venv/bin/python -c "import planted.nodes._solver"
