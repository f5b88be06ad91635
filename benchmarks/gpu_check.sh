#!/usr/bin/env bash
# The GPU check (docs/performance.md "On a GPU"): each learned method's inference on the synthetic
# scene and 20 training steps, on the CPU and on the GPU, timed; JSON lines to stdout and $OUT.
#
# Here (once, with network access to a package index): benchmarks/gpu_wheels.sh puts into .whl/ the
# pure-Python packages the device image lacks (hydra-core, omegaconf, antlr4 runtime, trimesh).
# On the GPU machine, from the repository root:
#     bash benchmarks/gpu_check.sh            # with .whl carried along
# Without a GPU it runs the CPU half only (a check of the script itself).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -d .whl ] && ls .whl/*.whl >/dev/null 2>&1; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/livepose-site .whl/*.whl
  export PYTHONPATH="/tmp/livepose-site:${PYTHONPATH:-}"
fi
export PYTHONPATH="$PWD:${PYTHONPATH:-}" PYTHONUNBUFFERED=1
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] && [ -z "${PYTHON:-}" ] && PY=.venv/bin/python
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || echo "no nvidia-smi: CPU only"
exec "$PY" benchmarks/gpu_check.py "$@"
