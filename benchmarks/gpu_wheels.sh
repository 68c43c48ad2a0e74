#!/usr/bin/env bash
# Downloads into benchmarks/wheels (ignored by git) the wheels that benchmarks/gpu_check.sh installs on a machine
# whose python has torch, numpy and tqdm but not the environments: gymnasium and its notifications package, and
# ale-py for the Atari row. PY is that machine's Python version (the device machines here: 3.12).
#   PY=3.12 bash benchmarks/gpu_wheels.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-3.12}
python3 -m pip download --quiet --disable-pip-version-check --only-binary=:all: --no-deps --python-version "$PY" \
  --platform manylinux_2_28_x86_64 --platform manylinux2014_x86_64 -d benchmarks/wheels \
  gymnasium==1.4.0 farama-notifications==0.0.4 ale-py==0.12.1
ls -la benchmarks/wheels >&2
