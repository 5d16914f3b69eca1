"""Column-by-column comparison of the base and main runs' logs and evaluations (timing columns left out).

    python compare.py [OUT]      (run.sh's scratch folder, default /tmp/ab)
"""

import csv
import glob
import sys

TIMING = {"images_per_s", "elapsed_s"}
AB = sys.argv[1] if len(sys.argv) > 1 else "/tmp/ab"


def rows(path):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(open(path))]


pairs = {
    "pre-training log": tuple(glob.glob(f"{AB}/{t}/cache/pretrain/*/metrics.csv") for t in ("base", "main")),
    "depth training log": ([f"{AB}/base/run/metrics.csv"], [f"{AB}/main/run/metrics.csv"]),
    "evaluation": ([f"{AB}/base/run/eval/metrics.csv"], [f"{AB}/main/run/eval/metrics.csv"]),
}  # fmt: skip
ok = True
for name, (a, b) in pairs.items():
    ra, rb = rows(a[0]), rows(b[0])
    same = ra == rb
    ok &= same
    print(f"{name}: {len(ra)} rows, {'identical to the last digit' if same else 'DIFFERENT'} ({a[0]} vs {b[0]})")
    for x, y in zip(ra, rb, strict=False):
        if x != y:
            print("  first difference:", x, y)
            break
print("commits:", open(f"{AB}/base/commit.txt").read().strip(), "vs", open(f"{AB}/main/commit.txt").read().strip())
sys.exit(0 if ok else 1)
