#!/usr/bin/env bash
# Sets up and generates the ego-hand dataset (human hands seen from the head;
# 3,000 episodes by default) into $EGOPM_EGOHAND_DATA or ~/.cache/egopm/data-egohand.
# Arguments are passed to tools/egohand/generate.py (see --help). Resumable:
# rerun it after an interruption and it keeps the shards already written.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/setup.sh
# tools/egohand/requirements.txt pins nothing that the shared venv lacks; install it
# only if an import is missing (the venv may have been made without it)
"$EGOPM_PY" -c "import mujoco, numpy, safetensors, PIL" 2>/dev/null ||
  "$EGOPM_PY" -m pip install -q --disable-pip-version-check -r tools/egohand/requirements.txt
LP_NUM_THREADS=1 exec "$EGOPM_PY" tools/egohand/generate.py "$@"
