"""Column-by-column comparison of the base and main runs' logs and evaluations (timing columns left out)."""

import csv
import glob
import sys

TIMING = {"images_per_s", "elapsed_s"}


def rows(path):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(open(path))]


pairs = {
    "pre-training log": (
        glob.glob("/tmp/ab/base/cache/pretrain/*/metrics.csv"),
        glob.glob("/tmp/ab/main/cache/pretrain/*/metrics.csv"),
    ),
    "depth training log": (["/tmp/ab/base/run/metrics.csv"], ["/tmp/ab/main/run/metrics.csv"]),
    "evaluation": (["/tmp/ab/base/run/eval/metrics.csv"], ["/tmp/ab/main/run/eval/metrics.csv"]),
}
ok = True
for name, (a, b) in pairs.items():
    ra, rb = rows(a[0]), rows(b[0])
    same = ra == rb
    ok &= same
    print(f"{name}: {len(ra)} rows, {'identical to the last digit' if same else 'DIFFERENT'} ({a[0]} vs {b[0]})")
    if not same:
        for x, y in zip(ra, rb):
            if x != y:
                print("  first difference:", x, y)
                break
print("commits:", open("/tmp/ab/base/commit.txt").read().strip(), "vs", open("/tmp/ab/main/commit.txt").read().strip())
sys.exit(0 if ok else 1)
