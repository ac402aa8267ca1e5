#!/usr/bin/env bash
# Create the reference venv (/work/main/.refvenv, gitignored) with CPU MuJoCo 3.11.0 and
# gymnasium-robotics 1.4.2. gymnasium-robotics 1.4.2's Fetch utilities fail with
# mujoco >= 3.12 (joint-type enum comparison), so mujoco is pinned to 3.11.0.
# Idempotent: re-running only installs what is missing.
set -euo pipefail
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
VENV="$REPO/.refvenv"
PY="${PYTHON:-python3.11}"

if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
if ! "$VENV/bin/python" - <<'PYEOF' 2>/dev/null
import importlib.metadata as m, sys
ok = m.version("mujoco") == "3.11.0" and m.version("gymnasium-robotics") == "1.4.2"
import gymnasium, gymnasium_robotics, numpy  # noqa: F401
sys.exit(0 if ok else 1)
PYEOF
then
  "$VENV/bin/python" -m pip install --quiet --upgrade pip
  "$VENV/bin/python" -m pip install --quiet "mujoco==3.11.0" "gymnasium-robotics==1.4.2" numpy
fi
"$VENV/bin/python" -c "import mujoco, gymnasium, gymnasium_robotics, numpy; print('refvenv ok: mujoco', mujoco.__version__, 'gymnasium', gymnasium.__version__, 'gymnasium-robotics', gymnasium_robotics.__version__, 'numpy', numpy.__version__)"
