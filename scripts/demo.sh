#!/usr/bin/env bash
# Sets up, builds the egopm CLI and runs it on the committed data: dataset
# statistics and two contact sheets of assets/episodes, then predictions
# (Stage I's boxes and narration, Stage II's frames) with the shipped
# weights on the committed examples (assets/examples), into out/.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/setup.sh
cargo build --release --locked --bin egopm
EGOPM=$CARGO_TARGET_DIR/release/egopm
mkdir -p out
"$EGOPM" data stats --data assets/episodes
"$EGOPM" data sheet --data assets/episodes --episode test/pick-place/200000 --out out/episode-sheet.png
"$EGOPM" data sheet --data assets/episodes --windows 8 --seed 0 --out out/window-sheet.png
for task in push pick-place door-open; do
  boxes=$("$EGOPM_PY" -c "import json,sys; e=[x for x in json.load(open('assets/examples/examples.json'))['examples'] if x['id']==sys.argv[1]][0]; print(';'.join(','.join(map(str,b)) for b in e['boxes'])); print(e['prompt'])" "$task")
  echo "== egopm predict: $task"
  "$EGOPM" predict --frames "assets/examples/$task-t0.png" "assets/examples/$task-t1.png" \
    --boxes "$(echo "$boxes" | sed -n 1p)" --prompt "$(echo "$boxes" | sed -n 2p)" --out "out/predict-$task"
done
echo "open out/episode-sheet.png and out/window-sheet.png to check the labels by eye,"
echo "and out/predict-*/overlay.png for the predicted boxes (yellow t=2, magenta t=3), narrations and the frames Stage II drew (t2.png, t3.png, steps/)"
