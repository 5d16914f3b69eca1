#!/usr/bin/env bash
# The default command, shortened (40 pre-training steps, 60 depth steps, 40 scenes), at two commits on this machine,
# each from an empty cache; then an evaluation on two test ξ. Compared column by column in compare.py.
#   run.sh BASE_TREE HEAD_TREE OUT    (two checkouts, e.g. git worktree add /work/wt-base COMMIT; OUT a scratch folder)
# The committed compare.txt: /work/wt-base at a41ef73, /work/wt-head at 18ecfcb; compare-startup.txt: 31add0f, 71ad104.
set -euo pipefail
source /work/venv/bin/activate
export MPLBACKEND=Agg
base_tree=${1:-/work/wt-base} head_tree=${2:-/work/wt-head} out=${3:-/tmp/ab}
mkdir -p "$out"
for tree in base main; do
  root=$base_tree; [ $tree = main ] && root=$head_tree
  rm -rf "$out/$tree"; mkdir -p "$out/$tree"
  git -C "$root" rev-parse --short HEAD > "$out/$tree/commit.txt"
  export DARSWIN_CACHE=$out/$tree/cache PYTHONPATH=$root
  python "$root/train.py" --xi-band medium --pretrain-steps 40 --steps 60 --panoramas 40 --val-every 30 --no-progress --workdir "$out/$tree/run" > "$out/$tree/train_log.txt" 2>&1
  python "$root/evaluate.py" --workdir "$out/$tree/run" --xi 0.3 0.6 --num-images 8 --no-progress > "$out/$tree/eval_log.txt" 2>&1
done
