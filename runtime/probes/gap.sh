#!/bin/bash
# The daemon's step against the in-process bench on the same steps (vg-jelly, beam 10), one runtime binary.
# Each round runs daemon, in-process, in-process, daemon (ABBA, so that a machine that drifts during a round
# moves both sides alike) and pairs them; the summary is the median over the pairs of the p50 ratio and p99 gap,
# and per stage the mean a step spends there, the daemon's (from its log) beside the in-process bench's: a mean, as
# about half the steps run no backbone (their frame set was seen before) and a median of that mix says little.
# STEPS (default 2400: about 1 400 steps) is bench --ipc's --steps; the in-process runs take as many steps as the
# daemon answered. ROUNDS (default 4). Pauses training jobs (export.sweep / export.train) while it runs.
# Writes build/gap/<time>/.
# usage: runtime/probes/gap.sh BINARY   (e.g. target/release/runtime)
set -u
cd "$(dirname "$0")/../.."
R=$1; N=${STEPS:-2400}; ROUNDS=${ROUNDS:-4}
O=build/gap/$(date +%H%M%S); mkdir -p $O
. runtime/probes/pause-training.sh; sleep 2
echo "load $(cut -d' ' -f1-3 /proc/loadavg) $(date +%T) $R" | tee $O/log.txt
daemon() {
  rm -f build/bench-ipc/*.log; $R bench --latency --ipc --steps $N --model models/vg-jelly --json $O/$1.json > /dev/null 2>&1
  mv build/bench-ipc/*-daemon.log $O/$1-daemon.log; rm -f build/bench-ipc/*-sim.log
}
inproc() {
  S=$(python3 -c "import json; print(json.load(open('$O/d$i.json'))['steps'])")
  $R bench --latency --steps $S --warmup 0 --model models/vg-jelly --json $O/$1.json > /dev/null 2>&1
}
for i in $(seq $ROUNDS); do
  daemon d$i; inproc p$i; inproc q$i; daemon e$i
done
python3 - $O $ROUNDS <<'PY' | tee -a $O/log.txt
import json, re, statistics as st, sys
o, rounds = sys.argv[1], int(sys.argv[2])
rx = re.compile(r"backbone ([\d.]+), head ([\d.]+), decoder ([\d.]+),")
def daemon(n):
    d = json.load(open(f"{o}/{n}.json"))
    rows = [[float(x) for x in m.groups()] for l in open(f"{o}/{n}-daemon.log") if (m := rx.search(l))]
    means = {k: st.mean(r[j] for r in rows) for j, k in enumerate(["backbone", "head", "decoder"])}
    return d["step_p50_ms"], d["step_p99_ms"], means
def inproc(n):
    s = json.load(open(f"{o}/{n}.json"))["stages"]
    return s["total"]["p50_ms"], s["total"]["p99_ms"], {k: s[k]["mean_ms"] for k in ["backbone", "head", "decoder"]}
ratios, gaps, stages = [], [], {"daemon": [], "in-process": []}
for i in range(1, rounds + 1):
    for dn, pn in ((f"d{i}", f"p{i}"), (f"e{i}", f"q{i}")):
        (d50, d99, dm), (p50, p99, pm) = daemon(dn), inproc(pn)
        ratios.append(d50 / p50); gaps.append(d99 - p99)
        stages["daemon"].append(dm); stages["in-process"].append(pm)
        print(f"round {i} {dn}/{pn}: daemon p50 {d50:.3f} p99 {d99:.3f} ms, in-process {p50:.3f} / {p99:.3f} "
              f"(p50 ratio {d50 / p50:.2f}, p99 gap {d99 - p99:+.2f} ms)")
print(f"median over {len(ratios)} pairs: p50 ratio {st.median(ratios):.2f} (range {min(ratios):.2f}-{max(ratios):.2f}), "
      f"p99 gap {st.median(gaps):+.2f} ms (range {min(gaps):+.2f} to {max(gaps):+.2f})")
for k in ["backbone", "head", "decoder"]:
    d, p = st.median(m[k] for m in stages["daemon"]), st.median(m[k] for m in stages["in-process"])
    print(f"  {k}, mean a step (median over runs): daemon {d:.3f} ms, in-process {p:.3f} ms, ratio {d / p if p else float('nan'):.2f}")
PY
echo "end load $(cut -d' ' -f1-3 /proc/loadavg) $(date +%T)" | tee -a $O/log.txt
