#!/bin/bash
# The daemon's step against the in-process bench on the same steps (vg-jelly, beam 10), for two runtime binaries
# in turn, three rounds; then the in-process bench with --idle-ms 0 / 5 / 20. STEPS (default 189: 115 steps) is
# bench --ipc's --steps; the in-process runs take as many steps as the daemon answered. A p99 of 115 steps is
# their second largest: STEPS=2400 (about 1 400 steps) gives one of the 14th largest.
# Pauses training jobs (export.sweep / export.train) while it runs. Writes build/gap/<time>/.
# usage: runtime/probes/gap.sh BEFORE_BINARY AFTER_BINARY   (e.g. a build of the previous commit, target/release/runtime)
set -u
cd "$(dirname "$0")/../.."
A=$1; B=$2; N=${STEPS:-189}
O=build/gap/$(date +%H%M%S); mkdir -p $O
. runtime/probes/pause-training.sh; sleep 2
echo "load $(cut -d' ' -f1-3 /proc/loadavg) $(date +%T)" | tee $O/log.txt
for i in 1 2 3; do
  for which in before after; do
    R=$A; [ $which = after ] && R=$B
    $R bench --latency --ipc --steps $N --model models/vg-jelly --json $O/ipc$i-$which.json > /dev/null 2>&1
    S=$(python3 -c "import json; print(json.load(open('$O/ipc$i-$which.json'))['steps'])")
    $B bench --latency --steps $S --warmup 0 --model models/vg-jelly --json $O/in$i-$which.json > /dev/null 2>&1
    python3 -c "
import json
d = json.load(open('$O/ipc$i-$which.json')); p = json.load(open('$O/in$i-$which.json'))['stages']['total']
print('$which, %d steps: daemon step p50 %.2f p99 %.2f ms, in-process %.2f / %.2f (p50 ratio %.2f, p99 gap %+.2f ms)' % (d['steps'], d['step_p50_ms'], d['step_p99_ms'], p['p50_ms'], p['p99_ms'], d['step_p50_ms'] / p['p50_ms'], d['step_p99_ms'] - p['p99_ms']))" | tee -a $O/log.txt
  done
  for idle in 0 5 20; do
    $B bench --latency --steps $S --warmup 0 --idle-ms $idle --model models/vg-jelly --json $O/idle$i-$idle.json > /dev/null 2>&1
    python3 -c "
import json; s = json.load(open('$O/idle$i-$idle.json'))['stages']['total']; print('in-process --idle-ms $idle: p50 %.3f p99 %.3f' % (s['p50_ms'], s['p99_ms']))" | tee -a $O/log.txt
  done
done
echo "end load $(cut -d' ' -f1-3 /proc/loadavg) $(date +%T)" | tee -a $O/log.txt
