#!/usr/bin/env bash
# The default command from an empty cache, then the evaluation; a snapshot of the tree at the commit in /work/wt-repro.
set -euo pipefail
source /work/venv/bin/activate
export DARSWIN_CACHE=/tmp/repro/cache MPLBACKEND=Agg PYTHONPATH=/work/wt-repro
cd /tmp/repro
git -C /work/wt-repro rev-parse --short HEAD > commit.txt
date -u +%FT%TZ > start.txt
/usr/bin/time -v python /work/wt-repro/train.py --xi-band medium --no-progress > train_log.txt 2> train_time.txt
/usr/bin/time -v python /work/wt-repro/evaluate.py --all-xi --no-progress > eval_log.txt 2> eval_time.txt
date -u +%FT%TZ > end.txt
