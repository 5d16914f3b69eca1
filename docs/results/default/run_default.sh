#!/usr/bin/env bash
# The README main command, alone, from an empty cache (scene rendering and pre-training included), timed.
set -uo pipefail
cd "$(dirname "$0")/../../.."
mkdir -p runs/final
export DARSWIN_CACHE=/work/cache_fresh_$(date +%s)
echo "cache $DARSWIN_CACHE" > runs/final/env.txt
date -u +%FT%TZ > runs/final/start.txt
/usr/bin/time -v python train.py --xi-band medium > runs/final/train_log.txt 2>&1
echo "train rc $?" >> runs/final/env.txt
date -u +%FT%TZ > runs/final/train_end.txt
/usr/bin/time -v python evaluate.py --all-xi > runs/final/eval_log.txt 2>&1
echo "eval rc $?" >> runs/final/env.txt
date -u +%FT%TZ > runs/final/end.txt
