#!/usr/bin/env bash
# Download, here, the wheels benchmarks/gpu_check.sh installs on the GPU machine (Python 3.12 there; its
# image has torch, numpy, scipy, scikit-image, numba, pluggy, pillow, tqdm, safetensors but not these).
set -euo pipefail
cd "$(dirname "$0")/.."
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >> .git/info/exclude
mkdir -p .whl
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d .whl \
  hydra-core==1.3.8 omegaconf==2.3.1 trimesh==5.2.4   # the pins of pyproject.toml
python3 -m pip wheel -q --no-deps -w .whl antlr4-python3-runtime==4.9.3   # an sdist only: built here (pure Python)
ls -la .whl
