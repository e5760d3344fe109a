#!/usr/bin/env bash
# The paper-scale path on one GPU in at most 8 minutes; prints one JSON line (benchmarks/gpu_check.py says
# what it measures). Usage, from the repository root on a machine with CUDA:
#   bash benchmarks/gpu_check.sh [--steps 50] [--batch 16] [--no-compile]
#   bash benchmarks/gpu_check.sh --dry-run      # every stage at tiny sizes on the CPU
# Record the line's figures in docs/performance.md ("GPU check").
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python3 )}
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
limit=${GPU_CHECK_SECONDS:-480}
set +e
timeout --signal=INT --kill-after=20 "$limit" "$PY" benchmarks/gpu_check.py "$@"
rc=$?
set -e
if [ "$rc" -eq 124 ] || [ "$rc" -eq 130 ]; then
  echo "{\"ok\": false, \"error\": \"gpu_check ran past ${limit} s\"}"
fi
exit "$rc"
