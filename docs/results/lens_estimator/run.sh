#!/usr/bin/env bash
# The lens estimator's committed results: train it with its recipe (timed, from an empty data cache), then score the
# default depth run with the true and the estimated lens on every test set (the 21 ξ sets and
# lens_estimation.auto_test_lenses()); the uniform-prior row trains with --lens-family as README.md gives it.
set -euo pipefail
OUT=docs/results/lens_estimator
DEPTH=${1:-runs/latest}          # a finished default depth run (python train.py --xi-band medium)
FRESH=$(mktemp -d)
DARSWIN_CACHE="$FRESH" /usr/bin/time -v python train.py --task lens --workdir runs/lens-estimator --no-progress \
    2> "$OUT/train_time.txt"   # the committed train_time_flip.txt is the flip-only run's
python evaluate.py --workdir "$DEPTH" --all-xi --lens auto --lens-model runs/lens-estimator --no-floor \
    --no-progress --out "$OUT/plots" | tee "$OUT/evaluate.txt"
mv "$OUT/plots/lens_auto.png" "$OUT/" && rm -r "$OUT/plots"
cp runs/lens-estimator/run.json "$OUT/estimator_run.json"
cp runs/lens-estimator/metrics.csv "$OUT/train_metrics.csv"
cp "$DEPTH/eval/lens_auto.csv" "$OUT/"
python docs/results/lens_estimator/robustness.py runs/lens-estimator > "$OUT/robustness.txt"
