#!/usr/bin/env bash
# The default command, shortened (40 pre-training steps, 60 depth steps, 40 scenes), at a41ef73 and at HEAD on this
# machine, each from an empty cache; then an evaluation on two test ξ. Compared column by column in compare.py.
set -euo pipefail
source /work/venv/bin/activate
export MPLBACKEND=Agg
cd /tmp/ab
for tree in base main; do
  root=/work/wt-$tree; [ $tree = main ] && root=/work/wt-head
  rm -rf $tree; mkdir -p $tree
  git -C $root rev-parse --short HEAD > $tree/commit.txt
  export DARSWIN_CACHE=/tmp/ab/$tree/cache PYTHONPATH=$root
  python $root/train.py --xi-band medium --pretrain-steps 40 --steps 60 --panoramas 40 --val-every 30 --no-progress --workdir /tmp/ab/$tree/run > $tree/train_log.txt 2>&1
  python $root/evaluate.py --workdir /tmp/ab/$tree/run --xi 0.3 0.6 --num-images 8 --no-progress > $tree/eval_log.txt 2>&1
done
