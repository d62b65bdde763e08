"""Cross-check `runtime eval --json` against the PyTorch reference, episode by episode.

python -m export.crosscheck build/eval-all.json
For every model and episode in the runtime's report, runs the reference (models/<name>/reference.pt, the
spec beam of export/beam.py, same K) and counts the episodes whose action sequences differ, and those whose
success differs. Differences come from float near-ties between tract and PyTorch.
"""
import argparse
import json
import sys
from pathlib import Path

import torch

from . import data
from .fixtures import feature_table, load_reference
from .agent import Agent


def crosscheck(report):
    torch.set_num_threads(1)
    worlds, episodes = data.load_worlds(), data.load_episodes()
    by_id = {(m, e["id"]): e for m in data.MAPS for e in episodes[m]}
    rows = []
    for r in report:
        ck, model, vocab, backbone = load_reference(data.ROOT / "models" / r["model"])
        feats = feature_table(backbone, ck["image"], worlds) if ck["kind"] == "vg" else None
        agent = Agent(model, vocab, worlds, feats)
        actions_differ = success_differ = ok = 0
        for e in r["episodes"]:
            ep = by_id[(e["map"], e["id"])]
            hy = agent.run(ep, r["beam"])
            ours = [data.ACTIONS[a] for a in hy.actions]
            actions_differ += ours != e["actions"]
            s = data.success(hy.pose, ep["goal_pose"])
            ok += s
            success_differ += bool(s) != e["success"]
        n = len(r["episodes"])
        rows.append((r["model"], r["beam"], n, actions_differ, success_differ, 100 * ok / n, r["success"]))
        print(f"{r['model']:>9} K={r['beam']:<2} {n} episodes: actions differ in {actions_differ}, success in "
              f"{success_differ}; reference {100 * ok / n:.2f} %, runtime {r['success']:.2f} %", flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("report", help="JSON written by runtime eval --json (one report or a list)")
    a = ap.parse_args()
    rep = json.loads(Path(a.report).read_text())
    rows = crosscheck(rep if isinstance(rep, list) else [rep])
    total = sum(r[2] for r in rows)
    differ = sum(r[4] for r in rows)
    print(f"success differs in {differ} of {total} episodes ({100 * differ / max(total, 1):.2f} %)")
    sys.exit(0)


if __name__ == "__main__":
    main()
