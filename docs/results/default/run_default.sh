#!/usr/bin/env bash
# The README main command, alone, from an empty cache (scene rendering and pre-training included), timed.
set -uo pipefail
cd "$(dirname "$0")/../../.."
out=runs/final_posconv
mkdir -p "$out"
export DARSWIN_CACHE=/work/cache_fresh_$(date +%s)
echo "cache $DARSWIN_CACHE" > "$out/env.txt"
date -u +%FT%TZ > "$out/start.txt"
/usr/bin/time -v python train.py --xi-band medium > "$out/train_log.txt" 2>&1
echo "train rc $?" >> "$out/env.txt"
date -u +%FT%TZ > "$out/train_end.txt"
/usr/bin/time -v python evaluate.py --all-xi > "$out/eval_log.txt" 2>&1
echo "eval rc $?" >> "$out/env.txt"
date -u +%FT%TZ > "$out/end.txt"
