"""Writes export/RESULTS.md (Table 1 layout) from models/<kind>-<map>/training.json.

python -m export.results
"""
import json
from pathlib import Path

from . import data

PAPER = {"lo": 60.50, "vg": 65.45}
NAMES = {"lo": "Language only", "vg": "Visually grounded"}


def load(models):
    out = {}
    for kind in ("lo", "vg"):
        for m in data.MAPS:
            p = Path(models) / f"{kind}-{m}" / "training.json"
            if p.exists():
                out[(kind, m)] = json.loads(p.read_text())
    return out


def pct(x):
    return f"{100 * x:.2f}"


def table(recs):
    lines = []
    for metric, title in (("success", "position + heading (the paper's metric)"),
                          ("position_success", "position only")):
        lines += [f"### Test success, {title}", "",
                  "| model | decoding | paper (avg) | grid | jelly | l | **ours (avg)** | ours − paper |",
                  "|---|---|---|---|---|---|---|---|"]
        for kind in ("lo", "vg"):
            for dec in ("greedy", "beam"):
                vals = [recs[(kind, m)]["results"][f"test_{dec}"][metric] if (kind, m) in recs else None
                        for m in data.MAPS]
                have = [v for v in vals if v is not None]
                avg = sum(have) / len(have) if len(have) == 3 else None
                paper = f"{PAPER[kind]:.2f}" if metric == "success" and dec == "beam" else "—"
                delta = f"{100 * avg - PAPER[kind]:+.2f}" if avg is not None and metric == "success" else "—"
                label = "greedy (K=1)" if dec == "greedy" else "beam (K=10)"
                lines.append(f"| {NAMES[kind]} | {label} | {paper} | " +
                             " | ".join(pct(v) if v is not None else "n/a" for v in vals) +
                             f" | **{pct(avg) if avg is not None else 'n/a'}** | {delta} |")
        lines.append("")
    return lines


def dev_table(recs):
    lines = ["### Dev success (model selection half), position + heading", "",
             "| model | decoding | grid | jelly | l | avg |", "|---|---|---|---|---|---|"]
    for kind in ("lo", "vg"):
        for dec in ("greedy", "beam"):
            vals = [recs[(kind, m)]["results"][f"dev_{dec}"]["success"] if (kind, m) in recs else None
                    for m in data.MAPS]
            avg = sum(vals) / 3 if all(v is not None for v in vals) else None
            lines.append(f"| {NAMES[kind]} | {dec} | " + " | ".join(pct(v) if v is not None else "n/a" for v in vals)
                         + f" | {pct(avg) if avg is not None else 'n/a'} |")
    lines.append("")
    lines += ["### Training runs", "", "| model | best epoch | epochs run | wall time (s) | config |",
              "|---|---|---|---|---|"]
    for (kind, m), r in sorted(recs.items()):
        c = r["config"]
        lines.append(f"| {kind}-{m} | {r['best_epoch']} | {r['epochs_run']} | {r['wall_time_seconds']} | "
                     f"batch {c['batch']}, dropout {c['dropout']}, word dropout {c['word_dropout']}, "
                     f"feature dropout {c.get('feat_dropout', 0.0)}, "
                     f"patience {c['patience']}, seed {c['seed']}"
                     + (f", features {c['features']}, swap {c['swap']}, modality dropout {c['modality_dropout']}, "
                        f"heading {c['heading']}, late {c['late']}" if "features" in c else "") + " |")
    lines.append("")
    return lines


def all_runs(train_dir):
    """Every navigation run under build/train (shipped or not): the configurations tried."""
    lines = ["### All navigation runs tried (build/train; success %, position + heading)", "",
             "| run | dropout / word / feature | best epoch | dev greedy | dev beam | test greedy | test beam |",
             "|---|---|---|---|---|---|---|"]
    for p in sorted(Path(train_dir).glob("*/results.json")):
        r = json.loads(p.read_text())
        c, res = r["config"], r["results"]
        lines.append(f"| {p.parent.name} | {c['dropout']} / {c['word_dropout']} / {c.get('feat_dropout', 0.0)} | "
                     f"{r['best_epoch']} | " + " | ".join(pct(res[k]["success"]) for k in
                                                         ("dev_greedy", "dev_beam", "test_greedy", "test_beam"))
                     + " |")
    return lines + [""]


def sweeps():
    """Seeded sweeps (export/sweep.py, export/runs.jsonl): mean test beam success per fold over seeds, with range."""
    from . import sweep
    if not sweep.RECORD.exists():
        return []
    return ["### Seeded sweeps (export/runs.jsonl; test beam K=10, mean over seeds, range in brackets)", "",
            "Configurations are compared on mean dev beam success; each row's arguments are in export/sweep.py.", "",
            sweep.table(), ""]


PARAGRAPHS_HEADING = "## Paragraphs (issue 11)"


def paragraphs(path=data.ROOT / "export" / "paragraphs.json"):
    """Issue 11's section from export/paragraphs.json (written by python -m export.paragraphs from the models
    present; the runtime's episode-by-episode agreement is recorded in it)."""
    if not Path(path).exists():
        return []
    p = json.loads(Path(path).read_text())
    rows = p["rows"]
    lo, hi = p["published"]
    sp = p["splitter"]
    lines = [PARAGRAPHS_HEADING, "",
             "Each paragraph of the held-out map (`Paragraph.<map>.json`, file order; first half dev, second half test) is "
             "run sentence by sentence with the receding-horizon beam (K = %d, the daemon's loop), each sentence from "
             "where the robot ended, from the paragraph path's first pose; success = the final pose equals the paragraph "
             "path's last pose. A sentence that reaches max steps (30) without STOP ends the paragraph there. "
             "*gold*: SAIL's `P-k` single sentences in the order of k; where some are missing (%s paragraphs with gaps "
             "or none, of %d) the ones that exist run, and a paragraph with none runs zero sentences (the robot stays "
             "at the start); every paragraph counts in both segmentations. *splitter*: the runtime's rule "
             "(`runtime/src/paragraph.rs`, `export/paragraphs.py`) on the paragraph text, what a robot gets; it splits "
             "%d of %d paragraphs with complete `P-k` exactly as SAIL did (**%.2f %%**)." % (
                 p["beam"], " / ".join(f"{m} {n}" for m, n in sp["with_gaps"].items()), sp["paragraphs"],
                 sp["exact"], sp["compared"], sp["share"]), "",
             f"Success in %, position and heading (position only in its column, averaged); published multi-sentence "
             f"results on SAIL are {lo:.0f}–{hi:.0f} % (Mei et al. 2016; Artzi & Zettlemoyer 2013). From the PyTorch "
             f"reference (`{p['command']}`):", "",
             "| model | segmentation | half | grid | jelly | l | **average** | position only | published |",
             "|---|---|---|---|---|---|---|---|---|"]
    for split in ("test", "dev"):
        for kind in ("lo", "vg"):
            for seg, label in (("gold", "gold `P-k`"), ("split", "splitter")):
                r = {x["heldout"]: x for x in rows if x["kind"] == kind and x["split"] == split and x["segmentation"] == seg}
                if not r:
                    continue
                cells = [f"{r[m]['success']:.2f}" if m in r else "n/a" for m in data.MAPS]
                avg = sum(x["success"] for x in r.values()) / len(r)
                pos = sum(x["position_success"] for x in r.values()) / len(r)
                n = " / ".join(str(r[m]["paragraphs"]) for m in data.MAPS if m in r)
                lines.append(f"| {NAMES[kind]} | {label} | {split} ({n}) | " + " | ".join(cells) +
                             f" | **{avg:.2f}**{'' if len(r) == 3 else ' (partial)'} | {pos:.2f} | "
                             f"{f'{lo:.0f}–{hi:.0f}' if split == 'test' else ''} |")
    cmp = p.get("runtime_vs_reference") or []
    if cmp:
        n = sum(c["paragraphs"] for c in cmp)
        a = sum(c["actions_differ"] for c in cmp)
        s = sum(c["success_differ"] for c in cmp)
        lines += ["", f"Runtime against reference (`runtime eval --paragraphs --all --split test|dev --json F`, then "
                      f"`--runtime F` above): {a} of {n} paragraph runs (models × halves × segmentations) have a "
                      f"different action sequence, {s} a different success."]
    else:
        lines += ["", "No runtime report was compared in this run (pass `--runtime F`)."]
    return lines + [""]


def main(models=data.ROOT / "models", out=data.ROOT / "export" / "RESULTS.md", preamble=None):
    recs = load(models)
    head = Path(out).read_text().split("<!-- table -->")[0] if Path(out).exists() else "# Results\n\n"
    body = ["<!-- table -->", ""] + table(recs) + dev_table(recs) + sweeps()
    train_dir = data.ROOT / "build" / "train"
    if any(train_dir.glob("*/results.json")):
        body += all_runs(train_dir)
    elif Path(out).exists() and "### All navigation runs" in Path(out).read_text():
        old = Path(out).read_text()
        # Up to the paragraph section, which is regenerated below.
        body += [old[old.index("### All navigation runs"):].split(PARAGRAPHS_HEADING)[0].rstrip("\n"), ""]
    body += paragraphs()
    Path(out).write_text(head + "\n".join(body))


if __name__ == "__main__":
    main()
