"""Where one group of models gains on another, episode by episode: success per kind of sentence.

python -m export.breakdown models/lo oracle-swap-md-nohead-kdvl2 oracle-swap-md-nohead-kdvl3 --folds grid l

The first name is the baseline, the rest are pooled (every trained seed of each configuration, or the shipped
model of a `models/<prefix>`). Test halves (`--split dev`: dev), beam 10, each group's success averaged over
its models. A sentence
is described by how many of the entity swap's words it has (train.LEXICON: items, floors, paintings), its
length in words and its gold length in actions.
"""
import argparse
import re

import numpy as np

from . import data

BINS = {"words": (6, 12), "gold actions": (3, 7)}  # upper edges; entity words are binned 0, 1, 2+
KINDS = ("entity words", *BINS)


def kinds(text, gold):
    """The bins of one episode: {"entity words": "0" | "1" | "2+", "words": "<=6" | "7-12" | "13+", ...}."""
    from .train import LEXICON
    words = data.tokenize(text)
    n = sum(w in LEXICON for w in words)
    def upto(v, edges):
        lo = 0
        for e in edges:
            if v <= e:
                return f"<={e}" if lo == 0 else f"{lo}-{e}"
            lo = e + 1
        return f"{lo}+"
    return {"entity words": "0" if n == 0 else "1" if n == 1 else "2+", "words": upto(len(words), BINS["words"]),
            "gold actions": upto(gold, BINS["gold actions"])}


def outcomes(configs, fold, split="test", K=10):
    """[models, episodes] bool: each trained model of `configs` on this fold's dev or test half."""
    import torch
    from .agent import Agent
    from .model import load_navigator
    from .train import feature_spec, load_features, trained_seeds
    torch.set_num_threads(1)
    worlds, (_, dev, test) = data.load_worlds(), data.splits(data.load_episodes(), fold)
    test = dev if split == "dev" else test
    tables = {}
    rows = []
    for name, ck in trained_seeds(configs, fold):
        feats = None
        if ck["kind"] == "vg":
            spec = feature_spec(ck["training"]["config"])
            if spec not in tables:
                tables[spec] = load_features(fold, worlds, *spec)
            feats = tables[spec]
        agent = Agent(load_navigator(ck), data.Vocab(ck["vocab"]), worlds, feats)
        rows.append([bool(data.success(agent.run(e, K).pose, e["goal_pose"])) for e in test])
        print(f"  {fold} {name}: {100 * np.mean(rows[-1]):.2f}", flush=True)
    return np.array(rows), test


def paired_interval(base, rest, draws=20_000, seed=0):
    """The difference in mean success (others − baseline, points) and its 95 % interval from a paired bootstrap over
    the episodes: how far the half's own sample of sentences moves the difference (the seeds' spread comes on top)."""
    d = rest.mean(0) - base.mean(0)
    rng = np.random.default_rng(seed)
    boots = d[rng.integers(0, len(d), (draws, len(d)))].mean(1)
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return 100 * d.mean(), 100 * lo, 100 * hi


def table(base, rest, test):
    """Lines: per bin, episodes, the baseline's and the others' mean success, the difference."""
    b, r = base.mean(0), rest.mean(0)
    ks = [kinds(e["text"], len(e["gold"])) for e in test]
    diff, lo, hi = paired_interval(base, rest)
    out = [f"all: {len(test)} episodes, baseline {100 * b.mean():.2f}, others {100 * r.mean():.2f} "
           f"({diff:+.2f}; 95 % interval over the episodes {lo:+.2f} to {hi:+.2f})"]
    for key in KINDS:
        for v in sorted({k[key] for k in ks}, key=lambda s: int(re.match(r"<?=?(\d+)", s).group(1))):
            ix = np.array([k[key] == v for k in ks])
            out.append(f"  {key:12} {v:5} {ix.sum():4d} episodes: baseline {100 * b[ix].mean():6.2f}, "
                       f"others {100 * r[ix].mean():6.2f} ({100 * (r[ix].mean() - b[ix].mean()):+6.2f})")
    every = rest.all(0); none = ~rest.any(0)
    out.append(f"  the baseline's models all succeed and every other fails: {(base.all(0) & none).sum()}; the "
               f"baseline's all fail and every other succeeds: {(~base.any(0) & every).sum()}; all fail: "
               f"{(~base.any(0) & none).sum()}")
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("base", help="the baseline: a sweep configuration or models/<prefix>")
    ap.add_argument("others", nargs="+", help="configurations (or models/<prefix>) pooled against it")
    ap.add_argument("--folds", nargs="+", choices=data.MAPS, default=list(data.MAPS))
    ap.add_argument("--split", choices=["dev", "test"], default="test")
    a = ap.parse_args()
    for fold in a.folds:
        base, test = outcomes([a.base], fold, a.split)
        rest, _ = outcomes(a.others, fold, a.split)
        print(f"{fold} {a.split}: {a.base} ({len(base)} models) against {' + '.join(a.others)} ({len(rest)} models)")
        print("\n".join(table(base, rest, test)), flush=True)


if __name__ == "__main__":
    main()
