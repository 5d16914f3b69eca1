#!/usr/bin/env bash
# The lens estimator's committed results: train it with its recipe (timed, from an empty data cache), then score a
# default depth run with the true and the estimated lens on every test set of the classic scenes (the 21 ξ sets and
# lens_estimation.auto_test_lenses()) and of the held-out style (ξ 0, 0.3, 0.6, 1 and the same lens sets). The
# classic-scenes rows (`*_classic*`) train with --scenes classic, the seed-1 rows with --seed 1; the uniform-prior
# row trains with --lens-family as README.md gives it.
set -euo pipefail
OUT=docs/results/lens_estimator
DEPTH=${1:-runs/latest}          # a finished default depth run (python train.py --xi-band medium)
FRESH=$(mktemp -d)
DARSWIN_CACHE="$FRESH" /usr/bin/time -v python train.py --task lens --workdir runs/lens-estimator --no-progress \
    2> "$OUT/train_time.txt"
python evaluate.py --workdir "$DEPTH" --all-xi --lens auto --lens-model runs/lens-estimator --no-floor \
    --no-progress --out "$OUT/plots" | tee "$OUT/evaluate.txt"
mv "$OUT/plots/lens_auto.png" "$OUT/" && rm -r "$OUT/plots"
cp "$DEPTH/eval/lens_auto.csv" "$OUT/"
python evaluate.py --workdir "$DEPTH" --scenes heldout --xi 0 0.3 0.6 1.0 --lens auto --lens-model runs/lens-estimator \
    --no-floor --no-progress --out "$OUT/plots" | tee "$OUT/evaluate_heldout.txt"
rm -r "$OUT/plots"
cp "$DEPTH/eval-heldout/lens_auto.csv" "$OUT/lens_auto_heldout.csv"
cp runs/lens-estimator/run.json "$OUT/estimator_run.json"
cp runs/lens-estimator/metrics.csv "$OUT/train_metrics.csv"
python docs/results/lens_estimator/robustness.py runs/lens-estimator > "$OUT/robustness.txt"
