"""Conformance fixtures from the committed models (PyTorch reference weights models/<name>/reference.pt).

python -m export.fixtures [--models models] [--out fixtures] [--only vg-jelly]
Writes fixtures/<model>/episodes.json and, for vg, frames.json + frames/*.png. Deterministic to the byte.
"""
import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import torch

from . import data
from .model import load_navigator, make_backbone
from .agent import Agent, Features, normalise

PER_MAP = 12          # episodes per map: 4 longest, 2 STOP-only, 6 evenly spaced
FRAMES_PER_MAP = 3


def r9(x):
    """float32 value, written with 9 significant digits (exactly round-trips a float32)."""
    return float(f"{float(np.float32(x)):.9g}")


def pick_episodes(eps):
    chosen = []
    by_len = sorted(range(len(eps)), key=lambda i: (-len(eps[i]["gold"]), i))
    chosen += by_len[:4]
    chosen += [i for i in range(len(eps)) if len(eps[i]["gold"]) == 1][:2]
    step = len(eps) / 7
    for k in range(1, 7):
        i = int(k * step)
        while i in chosen:
            i += 1
        chosen.append(i)
    assert len(set(chosen)) == PER_MAP
    return chosen


def load_reference(model_dir):
    ck = torch.load(Path(model_dir) / "reference.pt", map_location="cpu", weights_only=False)
    vocab = data.Vocab(ck["vocab"])
    model = load_navigator(ck)
    backbone = None
    if ck["kind"] == "vg":
        backbone = make_backbone(ck.get("arch", "compact"), ck.get("head_sizes"))
        backbone.load_state_dict(ck["backbone"])
        backbone.eval()
    return ck, model, vocab, backbone


@torch.no_grad()
def frame_features(backbone, image, paths):
    x = np.stack([data.load_png(p) for p in paths])
    return backbone(torch.from_numpy(normalise(x, image["mean"], image["std"]))).numpy()


def feature_table(backbone, image, worlds):
    """Features of every (map, node, direction) from the renderer's node PNGs, 4 views per backbone call
    (the runtime's batch shape)."""
    table = {}
    for m in data.MAPS:
        d = data.ensure_frames(m)
        w = worlds[m]
        t = np.zeros((len(w.nodes), 4, backbone.out_dim), np.float32)
        for i, (x, y) in enumerate(w.nodes):
            t[i] = frame_features(backbone, image, [d / f"{x}_{y}_{dr}.png" for dr in data.HEADINGS])
        table[m] = t
    return Features(table, worlds)


def pose_json(p):
    return {"x": int(p[0]), "y": int(p[1]), "heading": int(p[2])}


def write_model_fixtures(model_dir, out_root):
    torch.set_num_threads(1)
    ck, model, vocab, backbone = load_reference(model_dir)
    name = ck["name"]
    out = Path(out_root) / name
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    worlds = data.load_worlds()
    episodes = data.load_episodes()
    feats = feature_table(backbone, ck["image"], worlds) if ck["kind"] == "vg" else None
    agent = Agent(model, vocab, worlds, feats)
    rows = []
    for m in data.MAPS:
        for i in pick_episodes(episodes[m]):
            ep = episodes[m][i]
            g, b = agent.run(ep, 1), agent.run(ep, 10)
            rows.append({
                "id": ep["id"], "map": m, "text": ep["text"], "tokens": vocab.encode(ep["text"]),
                "start": pose_json(ep["start_pose"]), "gold": [data.ACTIONS[a] for a in ep["gold"]],
                "teacher_log_probs": [[r9(v) for v in lp] for lp in agent.teacher(ep)],
                "greedy": {"actions": [data.ACTIONS[a] for a in g.actions], "score": r9(g.score),
                           "final": pose_json(g.pose)},
                "beam": {"actions": [data.ACTIONS[a] for a in b.actions], "score": r9(b.score),
                         "final": pose_json(b.pose)},
            })
    (out / "episodes.json").write_text(json.dumps({"model": name, "beam_width": 10, "episodes": rows},
                                                  indent=1, sort_keys=True) + "\n")
    if ck["kind"] == "vg":
        (out / "frames").mkdir()
        frames = []
        for m in data.MAPS:
            d = data.ensure_frames(m)
            nodes = worlds[m].nodes
            for k in range(FRAMES_PER_MAP):
                x, y = nodes[(k * 7) % len(nodes)]
                dr = data.HEADINGS[k % 4]
                fn = f"{m}_{x}_{y}_{dr}.png"
                shutil.copyfile(d / f"{x}_{y}_{dr}.png", out / "frames" / fn)
                f = frame_features(backbone, ck["image"], [out / "frames" / fn])[0]
                frames.append({"file": f"frames/{fn}", "map": m, "x": int(x), "y": int(y), "direction": dr,
                               "features": [r9(v) for v in f]})
        (out / "frames.json").write_text(json.dumps({"size": ck["image"]["height"], "frames": frames},
                                                    indent=1, sort_keys=True) + "\n")
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", default=str(data.ROOT / "models"))
    ap.add_argument("--out", default=str(data.ROOT / "fixtures"))
    ap.add_argument("--only", nargs="*")
    a = ap.parse_args()
    for d in sorted(Path(a.models).iterdir()):
        if not (d / "reference.pt").exists() or (a.only and d.name not in a.only):
            continue
        print("fixtures for", d.name, "->", write_model_fixtures(d, a.out), flush=True)


if __name__ == "__main__":
    main()
