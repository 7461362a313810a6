#!/usr/bin/env bash
# Sets up and trains: the whole recipe that made the shipped teachers and
# student (train/recipe.py, docs/TRAINING.md), stage by stage from the
# dataset (bash scripts/generate-data.sh), into $EGOPM_CACHE/runs/recipe:
#   bash scripts/train.sh                      # every stage; reruns skip what is done and resume the rest
#   bash scripts/train.sh vae-sharp stage2-x0  # only these stages
#   bash scripts/train.sh --config smoke       # every stage for a few steps on assets/episodes (minutes)
#   bash scripts/train.sh --config joint       # the joint chain: both domains, the generative Stage II (docs/TRAINING.md)
#   bash scripts/train.sh --nproc 2            # each trainer on 2 processes (torchrun, data-parallel)
#   bash scripts/train.sh --list               # the stages and their commands
# Other options: python -m train.recipe --help. The stages that need the
# egopm CLI (quantize, test-eval) build it with cargo, or take $EGOPM_BIN;
# --no-egopm skips them.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/setup.sh
exec "$EGOPM_PY" -m train.recipe "$@"
