#!/bin/bash
# The runtime against onnxruntime native (`bench --latency --ort`, the engines taking turns episode by episode):
# ROUNDS rounds of vg-jelly and of lo-jelly (default 5 and 3), 1 000 steps each, then per-stage p50 ratios, their
# medians and ranges. Pauses training jobs (export.sweep / export.train) while it runs. Writes build/native/<time>/.
# usage: runtime/probes/native.sh BINARY   (a build with `--features ort`); VG_ROUNDS, LO_ROUNDS
set -u
cd "$(dirname "$0")/../.."
R=$1; O=build/native/$(date +%H%M%S); mkdir -p $O
. runtime/probes/pause-training.sh; sleep 5
for m in vg-jelly:${VG_ROUNDS:-5} lo-jelly:${LO_ROUNDS:-3}; do
  M=${m%%:*}
  for r in $(seq ${m##*:}); do
    echo "$M $r load $(cut -d' ' -f1-3 /proc/loadavg) $(date -u +%T)" | tee -a $O/log.txt
    $R bench --latency --ort --steps 1000 --model models/$M --json $O/$M.$r.json > $O/$M.$r.txt 2>&1 || { cat $O/$M.$r.txt; exit 1; }
    grep "episodes with" $O/$M.$r.txt
  done
done
echo "end load $(cut -d' ' -f1-3 /proc/loadavg) $(date -u +%T)" | tee -a $O/log.txt
python3 - $O <<'PY'
import glob, json, statistics as st, sys
for model in ("vg-jelly", "lo-jelly"):
    runs = [json.load(open(f)) for f in sorted(glob.glob(f"{sys.argv[1]}/{model}.*.json"))]
    print(f"{model}, {len(runs)} rounds: stage, tract p50, native p50, ratio median (range), per round")
    for s in ("preprocess", "backbone", "head", "decoder", "decoder_beam", "total"):
        v = [(d["stages"][s]["p50_ms"], d["native"]["stages"][s]["p50_ms"]) for d in runs]
        if not all(n for _, n in v):
            continue  # a language-only model has no backbone or head; a cached head runs in no step
        q = [t / n for t, n in v]
        print(f"  {s:13} {st.median(t for t, _ in v):.3f} {st.median(n for _, n in v):.3f} "
              f"{st.median(q):.2f} ({min(q):.2f}-{max(q):.2f})  {' / '.join(f'{x:.2f}' for x in q)}")
PY
