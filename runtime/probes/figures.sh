#!/bin/bash
# The README's "Current figures" at this checkout, in one window with the training jobs paused: the step and the
# backbone before and after a change (three rounds, the two binaries in the order before, after, after, before),
# the Python peers (export.bench --compare; they run target/release/runtime), the handoff, then native.sh and gap.sh.
# Writes build/figures/<time>/ (log.txt: load and time at each part; summary.txt).
# usage: runtime/probes/figures.sh BEFORE AFTER AFTER_ORT   (AFTER_ORT: AFTER's code built with --features ort)
set -u
cd "$(dirname "$0")/../.."
A=$1; B=$2; ORT=$3; O=build/figures/$(date +%H%M%S); mkdir -p $O
mark() { echo "$1: load $(cut -d' ' -f1-3 /proc/loadavg) $(date -u +%T) $(git rev-parse --short HEAD)" | tee -a $O/log.txt; }
(
. runtime/probes/pause-training.sh; sleep 5
mark start
for r in 1 2 3; do for w in A B B A; do
  X=$A; [ $w = B ] && X=$B
  $X bench --latency --steps 1000 --model models/vg-jelly --json $O/step-$r-$w.json > /dev/null 2>&1
  $X bench --backbone-only --steps 1000 --warmup 50 --model models/vg-jelly --json $O/bb-$r-$w.json > /dev/null 2>&1
  $X profile --graph backbone --runs 1000 --model models/vg-jelly > $O/profile-$r-$w.txt 2>&1
done; done
mark "before/after done"
for i in 1 2 3; do .venv/bin/python -m export.bench --model models/vg-jelly --compare --steps 300 --threads 1 > $O/py$i.txt 2>&1; done
.venv/bin/python -m export.bench --model models/vg-jelly --backbone-only --compare --steps 1000 --warmup 50 --threads 1 > $O/py-bb.txt 2>&1
mark "python peers done"
for i in 1 2 3; do $B bench-ipc > $O/ipc$i.txt 2>&1; done
mark "handoff done"
)
runtime/probes/native.sh $ORT > $O/native.txt 2>&1
mark "native done"
runtime/probes/gap.sh $B > $O/gap.txt 2>&1
mark end
python3 - $O <<'PY' | tee $O/summary.txt
import glob, json, re, sys
o = sys.argv[1]
def stage(d, s, k="p50_ms"):
    return d["stages"][s][k]
for r in (1, 2, 3):
    a, b = (json.load(open(f"{o}/step-{r}-{w}.json")) for w in "AB")
    ba, bb = (json.load(open(f"{o}/bb-{r}-{w}.json")) for w in "AB")
    pa, pb = (re.search(r"at 4 rows: ([\d.]+) us", open(f"{o}/profile-{r}-{w}.txt").read()).group(1) for w in "AB")
    print(f"round {r} (the later run of each): step p50 {stage(a, 'total'):.3f} -> {stage(b, 'total'):.3f} ms "
          f"({stage(b, 'total') / stage(a, 'total'):.2f}x), p99 {stage(a, 'total', 'p99_ms'):.2f} -> {stage(b, 'total', 'p99_ms'):.2f}; "
          f"backbone-only preprocess + backbone {stage(ba, 'preprocess'):.3f} + {stage(ba, 'backbone'):.3f} -> "
          f"{stage(bb, 'preprocess'):.3f} + {stage(bb, 'backbone'):.3f} ms; tract's backbone graph {pa} -> {pb} us")
for f in sorted(glob.glob(f"{o}/py*.txt")) + sorted(glob.glob(f"{o}/ipc*.txt")):
    lines = open(f).read().strip().splitlines()
    print(f"--- {f.rsplit('/', 1)[1]}"); print("\n".join(lines[-8:]))
for f in ("native.txt", "gap.txt"):
    print(f"--- {f}"); print(open(f"{o}/{f}").read().strip())
PY
