#!/usr/bin/env bash
# Sets up and generates the full Meta-World MT10 dataset (3,000 episodes by
# default) into $EGOPM_DATA or ~/.cache/egopm/data. Arguments are passed to
# tools/metaworld/generate.py (see --help). Resumable: rerun it after an
# interruption and it keeps the shards already written.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/setup.sh
LP_NUM_THREADS=1 exec "$EGOPM_PY" tools/metaworld/generate.py "$@"
