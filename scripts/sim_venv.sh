#!/usr/bin/env bash
# Create .venv-sim: Python >= 3.12 (LeRobot 0.6 needs it) with LeRobot, the MuJoCo envs (SO-101, ALOHA,
# Meta-World v3, LIBERO with its scene assets), this package and its LeRobot plugin, at the versions in constraints/sim.txt.
# Usage: bash scripts/sim_venv.sh [venv-dir]
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${1:-.venv-sim}"
python=""
for candidate in python3.13 python3.12 "$(pyenv root 2>/dev/null)/versions/3.12.1/bin/python3.12"; do
  if command -v "$candidate" >/dev/null 2>&1 && "$candidate" -c 'import sys; sys.exit(sys.version_info < (3, 12))' 2>/dev/null; then
    python="$candidate"
    break
  fi
done
if [ -z "$python" ]; then
  echo "sim_venv.sh: LeRobot 0.6 needs Python >= 3.12; install one (pyenv install 3.12) and retry" >&2
  exit 1
fi
[ -x "$venv/bin/python" ] || "$python" -m venv "$venv"
"$venv/bin/pip" install -q -c constraints/sim.txt -e ".[sim,libero,test]" -e plugins/lerobot_policy_pdvla -e plugins/lerobot_robot_pdvla_sim
