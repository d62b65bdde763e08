"""Paragraphs (issue 11): the reference of `runtime eval --paragraphs`, and the sentence splitter.

The splitter (the same rule as runtime/src/paragraph.rs):
1. a sentence ends at every ".", "!" or "?"; pieces are trimmed;
2. a piece with no word (tokenizer words: runs of ASCII letters and digits) is dropped;
3. a piece that is only a position label is dropped: words "this|that is N" or
   "this|that is position|postion|pos|p N", N a digit 1-9 or a number word one-nine.

Evaluation: the held-out map's paragraphs (file order; first half dev, second half test); the robot starts at
the paragraph path's first pose, runs each sentence with the receding-horizon beam (plan from the committed
state, commit the first action; the daemon's loop), each sentence from where the last ended; a sentence that
reaches max steps without STOP ends the paragraph; success = final pose == the paragraph path's last pose.
Segmentations: "gold" (SAIL's P-k single sentences that exist, in k order; none = zero sentences) and "split".

python -m export.paragraphs [--models models] [--splits test dev] [--runtime build/paragraphs-test.json ...]
    [--out export/paragraphs.json]
Runs every lo-*/vg-* model under --models (whatever is there), writes the summary JSON that results.py turns
into RESULTS.md's "Paragraphs (issue 11)" section; with --runtime (JSON of `runtime eval --paragraphs --all
--json F`), also compares the runtime's actions with the reference's paragraph by paragraph.
"""
import argparse
import json
import re
import sys
import time
from pathlib import Path

import torch

from . import data
from .agent import Agent
from .beam import beam_search

NUMBERS = {"1", "2", "3", "4", "5", "6", "7", "8", "9",
           "one", "two", "three", "four", "five", "six", "seven", "eight", "nine"}
PUBLISHED = (26.0, 35.0)  # Mei et al. 2016; Artzi & Zettlemoyer 2013
SEGMENTATIONS = ["gold", "split"]


def is_position_label(sentence):
    w = data.tokenize(sentence)
    if len(w) not in (3, 4) or w[0] not in ("this", "that") or w[1] != "is" or w[-1] not in NUMBERS:
        return False
    return len(w) == 3 or w[2] in ("position", "postion", "pos", "p")


def split_sentences(text):
    pieces = (s.strip() for s in re.split(r"[.!?]", text))
    return [s for s in pieces if data.tokenize(s) and not is_position_label(s)]


def load_paragraphs(d=None):
    """Per map: paragraphs (id, text, start/goal poses, the runtime's split) with their gold P-k sentences."""
    d = Path(d) if d else data.data_dir()
    if not (d / "l.paragraphs.json").exists():
        data.runtime("dataset", "--out", d)
    episodes = data.load_episodes(d)
    out = {}
    for m in data.MAPS:
        ps = json.loads((d / f"{m}.paragraphs.json").read_text())
        singles = {}
        for e in episodes[m]:
            pid, _, k = e["id"].rpartition("-")
            if pid and k.isdigit():
                singles.setdefault(pid, []).append((int(k), e["text"]))
        for p in ps:
            p["start_pose"] = (p["start"]["x"], p["start"]["y"], p["start"]["heading"])
            p["goal_pose"] = (p["goal"]["x"], p["goal"]["y"], p["goal"]["heading"])
            g = sorted(singles.get(p["id"], []))
            p["gold"] = [t for _, t in g]
            p["gold_gaps"] = not g or [k for k, _ in g] != list(range(1, len(g) + 1))
        out[m] = ps
    return out


def splitter_share(paragraphs):
    """(exact, compared): paragraphs with complete P-k whose split has the same sentences (same words)."""
    exact = compared = 0
    for ps in paragraphs.values():
        for p in ps:
            if p["gold_gaps"]:
                continue
            compared += 1
            ours = [data.tokenize(s) for s in split_sentences(p["text"])]
            exact += ours == [data.tokenize(s) for s in p["gold"]]
    return exact, compared


def halves(ps):
    n = len(ps) // 2
    return {"dev": ps[:n], "test": ps[n:]}


def run_paragraph(agent, m, start, sentences, K, max_steps=data.MAX_STEPS):
    """Returns (actions per sentence run, final pose, end, 1-based sentence that ended early or None)."""
    w = agent.worlds[m]
    pose, out = start, []
    for k, s in enumerate(sentences):
        try:
            states, mask, h, c = agent.encode(s)
        except ValueError:
            return out, pose, "unreadable", k + 1
        prev, acts = None, []
        while True:
            first = []

            def score(poses, prevs, hs, cs):
                lp, hs, cs = agent.decode(m, states, mask, poses, prevs, hs, cs)
                if not first:  # the robot's own state after this pose: the first round has one row, the root
                    first.append((hs[0], cs[0]))
                return lp, hs, cs

            # The receding-horizon step: the spec beam from the robot's committed state; commit its first action.
            hy = beam_search(score, w.can_move, w.step, pose, h, c, K=K, max_steps=max_steps - len(acts), prev=prev)
            a = hy.actions[0]
            (h, c), prev = first[0], a
            pose = w.step(pose, a)
            acts.append(a)
            if a == data.STOP or len(acts) >= max_steps:
                break
        out.append(acts)
        if acts[-1] != data.STOP:
            return out, pose, "max_steps", k + 1
    return out, pose, "stop", None


def sentences_of(p, seg):
    return p["gold"] if seg == "gold" else split_sentences(p["text"])


def evaluate_model(model_dir, paragraphs, splits, K, worlds, say=print):
    from .fixtures import feature_table, load_reference
    ck, model, vocab, backbone = load_reference(model_dir)
    heldout = json.loads((Path(model_dir) / "manifest.json").read_text())["heldout"]
    feats = feature_table(backbone, ck["image"], worlds) if ck["kind"] == "vg" else None
    agent = Agent(model, vocab, worlds, feats)
    rows = {}
    for split in splits:
        for seg in SEGMENTATIONS:
            t0 = time.time()
            eps = []
            for p in halves(paragraphs[heldout])[split]:
                acts, pose, end, at = run_paragraph(agent, heldout, p["start_pose"], sentences_of(p, seg), K)
                eps.append({"id": p["id"], "actions": [[data.ACTIONS[a] for a in s] for s in acts], "final_pose": list(pose),
                            "end": end, "success": data.success(pose, p["goal_pose"]),
                            "position_success": data.position_success(pose, p["goal_pose"])})
            n = max(len(eps), 1)
            rows[(split, seg)] = {"model": Path(model_dir).name, "kind": ck["kind"], "heldout": heldout, "split": split,
                                  "segmentation": seg, "beam": K, "paragraphs": len(eps),
                                  "success": 100 * sum(e["success"] for e in eps) / n,
                                  "position_success": 100 * sum(e["position_success"] for e in eps) / n,
                                  "max_steps": sum(e["end"] == "max_steps" for e in eps),
                                  "unreadable": sum(e["end"] == "unreadable" for e in eps),
                                  "episodes": eps}
            say(f"{Path(model_dir).name:>9} {split:<4} {seg:<5} {len(eps)} paragraphs: success "
                f"{rows[(split, seg)]['success']:.2f} %, position only {rows[(split, seg)]['position_success']:.2f} % "
                f"({time.time() - t0:.0f} s)")
    return rows


def compare(reference_rows, runtime_reports):
    """Per runtime report (model, split, segmentation): paragraphs whose actions / success differ from the
    reference's. Returns a list of dicts."""
    out = []
    for r in runtime_reports:
        key = (r["model"], r["split"], r["segmentation"])
        ref = reference_rows.get(key)
        if ref is None:
            continue
        by_id = {e["id"]: e for e in ref["episodes"]}
        actions = success = 0
        for e in r["paragraphs"]:
            x = by_id[e["id"]]
            actions += x["actions"] != e["actions"]
            success += x["success"] != e["success"]
        out.append({"model": r["model"], "split": r["split"], "segmentation": r["segmentation"],
                    "paragraphs": len(r["paragraphs"]), "actions_differ": actions, "success_differ": success,
                    "runtime_success": r["success"], "reference_success": ref["success"]})
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", default=str(data.ROOT / "models"))
    ap.add_argument("--splits", nargs="+", default=["test", "dev"])
    ap.add_argument("--beam", type=int, default=10)
    ap.add_argument("--runtime", nargs="*", default=[], help="JSON of runtime eval --paragraphs [--all] --json F")
    ap.add_argument("--out", default=str(data.ROOT / "export" / "paragraphs.json"))
    ap.add_argument("--only", nargs="*", help="model folder names (default: every lo-* and vg-*)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    worlds, paragraphs = data.load_worlds(), load_paragraphs()
    exact, compared = splitter_share(paragraphs)
    print(f"splitter: {exact} of {compared} paragraphs with complete P-k split exactly as SAIL did "
          f"({100 * exact / compared:.2f} %)")
    dirs = sorted(d for d in Path(a.models).iterdir() if (d / "manifest.json").exists() and (d / "reference.pt").exists()
                  and d.name.split("-")[0] in ("lo", "vg") and (not a.only or d.name in a.only))
    rows = {}
    for d in dirs:
        for (split, seg), row in evaluate_model(d, paragraphs, a.splits, a.beam, worlds).items():
            rows[(d.name, split, seg)] = row
    runtime = []
    for f in a.runtime:
        rep = json.loads(Path(f).read_text())
        runtime += rep if isinstance(rep, list) else [rep]
    cmp = compare(rows, runtime)
    for c in cmp:
        print(f"runtime vs reference {c['model']} {c['split']} {c['segmentation']}: {c['paragraphs']} paragraphs, actions "
              f"differ in {c['actions_differ']}, success in {c['success_differ']} (runtime {c['runtime_success']:.2f} %, "
              f"reference {c['reference_success']:.2f} %)")
    n_gaps = {m: sum(p["gold_gaps"] for p in ps) for m, ps in paragraphs.items()}
    summary = {
        "schema": "sailnav-paragraphs/1",
        "command": "python -m export.paragraphs " + " ".join(sys.argv[1:]),
        "beam": a.beam,
        "published": list(PUBLISHED),
        "splitter": {"exact": exact, "compared": compared, "share": 100 * exact / compared,
                     "paragraphs": sum(len(ps) for ps in paragraphs.values()), "with_gaps": n_gaps},
        "models": {d.name: json.loads((d / "training.json").read_text()).get("commit") if (d / "training.json").exists() else None
                   for d in dirs},
        "rows": [{k: v for k, v in row.items() if k != "episodes"} for row in rows.values()],
        "runtime_vs_reference": cmp,
    }
    Path(a.out).write_text(json.dumps(summary, indent=1) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
