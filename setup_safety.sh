#!/usr/bin/env bash
# Builds .venv-safety, the Python 3.10 environment of rde_wcsac.py on Safety-Gymnasium (the paper's Safety Gym
# tasks): requirements-safety.txt, then requirements-safety-nodeps.txt without dependencies. Why a separate
# environment: see requirements-safety.txt. Then: .venv-safety/bin/python rde_wcsac.py --env SafetyPointGoal1-v0
#   bash setup_safety.sh                    # PYTHON310=/path/to/python3.10 to choose the interpreter
set -euo pipefail
cd "$(dirname "$0")"
VENV=${VENV:-.venv-safety}
PY=${PYTHON310:-}
if [ -z "$PY" ]; then
  for candidate in python3.10 "$(command -v pyenv >/dev/null 2>&1 && pyenv root)/versions/3.10"*/bin/python; do
    if command -v "$candidate" >/dev/null 2>&1 && "$candidate" -c 'import sys; assert sys.version_info[:2] == (3, 10)' 2>/dev/null; then
      PY=$candidate
      break
    fi
  done
fi
if [ -z "$PY" ] || ! "$PY" -c 'import sys, venv; assert sys.version_info[:2] == (3, 10)' 2>/dev/null; then
  echo "setup_safety.sh: error: Safety-Gymnasium 1.0.0 needs Python 3.10, and none was found (python3.10 on PATH, pyenv's 3.10, or PYTHON310=/path/to/python3.10)" >&2
  exit 2
fi
"$PY" -m venv "$VENV"
"$VENV/bin/pip" install --quiet --disable-pip-version-check -r requirements-safety.txt
"$VENV/bin/pip" install --quiet --disable-pip-version-check --no-deps -r requirements-safety-nodeps.txt
MUJOCO_GL=disable "$VENV/bin/python" -c 'import safety_gymnasium; safety_gymnasium.make("SafetyPointGoal1-v0").reset(seed=0)' >/dev/null
echo "setup_safety.sh: $VENV is ready ($("$VENV/bin/python" --version)); run: $VENV/bin/python rde_wcsac.py --env SafetyPointGoal1-v0" >&2
