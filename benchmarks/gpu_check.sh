#!/usr/bin/env bash
# The prepared GPU check (benchmarks/gpu_check.py). On a machine whose python has torch but not the environments (the
# device machines of this workplace reach no registry), it first installs the wheels that benchmarks/gpu_wheels.sh
# put in benchmarks/wheels, into a folder of its own on PYTHONPATH.
#   bash benchmarks/gpu_check.sh                 # CUDA, 3000 steps after 1000 random ones per run
#   bash benchmarks/gpu_check.sh --quick         # 600 steps after 200 random ones, small networks
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
export MUJOCO_GL=disable
if ! "$PYTHON" -c "import gymnasium, tqdm" 2>/dev/null; then
  [ -d benchmarks/wheels ] || { echo "gpu_check.sh: error: $PYTHON lacks gymnasium and benchmarks/wheels is missing" \
    "(bash benchmarks/gpu_wheels.sh)" >&2; exit 2; }
  lib=$(mktemp -d)
  "$PYTHON" -m pip install --quiet --no-index --no-deps --target "$lib" benchmarks/wheels/*.whl
  export PYTHONPATH="$lib${PYTHONPATH:+:$PYTHONPATH}"
fi
"$PYTHON" benchmarks/gpu_check.py "$@"
