"""A perception backbone's held-out recognition of the SAIL node frames under the five camera changes.

python -m export.camera                                   # the shipped backbone (models/vg-l's)
python -m export.camera --backbone build/train/perception-patch.pt
python -m export.camera --changed grid tint               # the frames where a change alters what a head reads

The frames are `runtime render --map M --size 64 --perturb KIND`, the same change `runtime eval --perturb KIND` and
`runtime robustness` apply, rendered once into build/frames/<map>-<kind> (data.ensure_frames). Every SAIL map is
unseen by the backbone, so each column is held-out recognition; `runtime robustness` measures what the navigator
makes of it.
"""
import argparse
import json
from pathlib import Path

import numpy as np
import torch

from . import data
from .model import CNN_KERNEL, Perception
from .train import PERCEPTION_HEADS, load_frames, normalise, recognition, shipped

CHANGES = ["dark", "bright", "tint", "blur", "noise"]  # runtime/src/perturb.rs, less `random`


def load_backbone(path):
    """(net, image) from a shipped model folder (its reference.pt's backbone) or a perception checkpoint."""
    p = Path(path)
    if p.is_dir():
        ck = shipped(p)
        if ck.get("arch") != "perception":
            raise SystemExit(f"{p} has no perception backbone (a {ck.get('kind', '?')} model of arch "
                             f"{ck.get('arch')!r}); give a vg model folder, such as models/vg-l")
        weights = ck["backbone"]
    else:
        if not p.exists():
            raise SystemExit(f"{p}: no such backbone (a model folder such as models/vg-l, or build/train/perception-*.pt)")
        ck = torch.load(p, map_location="cpu", weights_only=False)
        weights = ck["model"]
    net = Perception(ck["head_sizes"], kernel=CNN_KERNEL[ck["cnn"]])
    net.load_state_dict(weights)
    return net.eval(), ck["image"]


def table(net, image, maps=data.MAPS, changes=CHANGES):
    """{map: {"clean" or change: {head: {"accuracy", "baseline"}}}}."""
    out = {}
    for m in maps:
        for kind in [None, *changes]:
            x, y, _ = load_frames(data.ensure_frames(m, change=kind), PERCEPTION_HEADS)
            out.setdefault(m, {})[kind or "clean"] = recognition(net, x, y, PERCEPTION_HEADS, image["mean"], image["std"])
    return out


def changed(net, image, m, kind):
    """The node frames of map `m` where change `kind` alters a head's answer: [(node, direction, [(head, right clean,
    right changed)])], in `runtime render` order."""
    out = []
    answers = []
    for k in (None, kind):
        x, y, lab = load_frames(data.ensure_frames(m, change=k), PERCEPTION_HEADS)
        with torch.no_grad():
            z = net.logits(torch.from_numpy(normalise(x, image["mean"], image["std"])))
        answers.append(np.stack([z[h].argmax(-1).numpy() for h in range(len(PERCEPTION_HEADS))], 1))
    (a, b), right = answers, y
    for i, v in enumerate(lab["views"]):
        heads = [(h, bool(a[i, k] == right[i, k]), bool(b[i, k] == right[i, k]))
                 for k, h in enumerate(PERCEPTION_HEADS) if a[i, k] != b[i, k]]
        if heads:
            out.append((tuple(v["node"]), v["direction"], heads))
    return out


def markdown(t):
    cols = ["clean", *CHANGES]
    lines = ["| map | what | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for m, by in t.items():
        mean = {k: 100 * np.mean([v["accuracy"] for v in r.values()]) for k, r in by.items()}
        item = {k: 100 * r["item_visible"]["accuracy"] for k, r in by.items()}
        lines.append(f"| {m} | mean over the {len(PERCEPTION_HEADS)} heads | " + " | ".join(f"{mean[c]:.2f}" for c in cols) + " |")
        lines.append(f"| {m} | item in view | " + " | ".join(f"{item[c]:.1f}" for c in cols) + " |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backbone", default="models/vg-l",
                    help="a model folder with a perception backbone, or a perception checkpoint (build/train/...)")
    ap.add_argument("--json", type=Path, help="also write the whole table here")
    ap.add_argument("--changed", nargs=2, metavar=("MAP", "KIND"), help="list the frames of MAP where change KIND "
                    "alters a head's answer (+ right, - wrong; clean > changed) instead of the table")
    a = ap.parse_args()
    torch.set_num_threads(1)
    if a.changed:
        m, kind = a.changed
        if m not in data.MAPS or kind not in CHANGES:
            ap.error(f"--changed MAP KIND: MAP one of {', '.join(data.MAPS)}, KIND one of {', '.join(CHANGES)}")
        frames = changed(*load_backbone(a.backbone), m, kind)
        for node, d, heads in frames:
            print(f"{m} {node[0]}_{node[1]}_{d}: " + ", ".join(f"{h} {'+-'[not c]}>{'+-'[not k]}" for h, c, k in heads))
        print(f"{len(frames)} frames of {m} read otherwise under {kind}")
        return
    t = table(*load_backbone(a.backbone))
    print(markdown(t))
    if a.json:
        a.json.write_text(json.dumps(t, indent=1))


if __name__ == "__main__":
    main()
