"""Templated instructions on the training maps: routes whose words can only be followed by looking.

SAIL's ~2 000 training sentences mostly say "turn left" or "go forward twice"; the ones that name a floor or an
item are few, and each names the same few places. Templated episodes ("walk to the easel", "turn to face the
brick hall", "take the blue path to the grassy hall") are generated from the map's own facts (items at nodes,
floor of each segment), at random poses, with the gold actions by SAIL's conventions. With the entity swap
(train.py) every such sentence names a random entity, so the only way to follow it is to match the word with
the features. They join the training half only (never dev or test), and use only words of SAIL's training
sentences.

python -m export.templates --map grid --count 10     # print a few
"""
import argparse

import numpy as np

from . import data
from .data import LEFT, MOVE, RIGHT, STOP

# what to call an entity: the commonest words people use in SAIL (train.SAY lists the swap's; kept apart so the
# swap stays free to re-dress these sentences like any other)
ITEM = {"sofa": ["sofa", "bench"], "chair": ["chair"], "easel": ["easel"], "hatrack": ["hatrack", "coat rack"],
        "lamp": ["lamp"], "barstool": ["stool"]}
FLOOR = {"blue": ["blue", "blue tiled"], "brick": ["brick", "red brick"], "concrete": ["concrete", "cement"],
         "flower": ["pink", "flowered"], "grass": ["green", "grass"], "gravel": ["stone", "black"],
         "wood": ["wooden", "wood"], "yellow": ["yellow", "octagon"]}
HALL = ["hall", "hallway", "path", "alley", "carpet"]
SIDE = {LEFT: "left", RIGHT: "right"}

SAY = {
    "face_floor": ["turn to face the {F} {H}", "face the {F} {H}", "turn so that you face the {F} {H}",
                   "orient yourself to face the {F} {H}", "turn to the {F} {H}"],
    "turn_onto": ["turn {S} onto the {F} {H}", "take a {S} onto the {F} {H}", "turn {S} into the {F} {H}",
                  "make a {S} onto the {F} {H}"],
    "to_item": ["go forward to the {I}", "walk to the {I}", "move to the {I}", "go forward until you reach the {I}",
                "walk forward until you get to the {I}"],
    "to_floor": ["go forward to the {F} {H}", "walk to the intersection with the {F} {H}",
                 "follow this {H} to the {F} {H2}", "take the {Fc} {H} to the {F} {H2}",
                 "go forward until you reach the {F} {H}"],
    "to_end": ["go to the end of the {H}", "walk forward until you reach the wall", "go all the way down the {H}"],
    "turn_at_item": ["turn {S} at the {I}", "take a {S} at the {I}", "at the {I} turn {S}", "make a {S} at the {I}"],
    "turn_at_floor": ["turn {S} at the {F} {H}", "take a {S} onto the {F} {H}", "at the {F} {H} turn {S}"],
    "face_then_item": ["face the {F} {H} and walk to the {I}", "turn to face the {F} {H} and go forward to the {I}"],
}


def _turn(h, target):
    """SAIL's turns from heading h to target: one LEFT or RIGHT, two RIGHTs for 180."""
    d = (target - h) % 360
    return {0: [], 90: [RIGHT], 180: [RIGHT, RIGHT], 270: [LEFT]}[d]


class Map:
    """The facts the templates speak of: per pose, the corridor ahead and what each segment and node holds."""

    def __init__(self, world):
        self.w = world

    def floor_ahead(self, pose):
        nxt = self.w.ahead(pose)
        if nxt is None:
            return None
        return self.w.floor[(self.w.node_index[pose[:2]], self.w.node_index[nxt[:2]])]

    def corridor(self, pose):
        """Poses reached by MOVE after MOVE (not the start), until the hall ends."""
        out, p = [], pose
        while (p := self.w.ahead(p)) is not None and len(out) < data.MAX_STEPS - 2:
            out.append(p)
        return out

    def item(self, pose):
        it = self.w.items[self.w.node_index[pose[:2]]]
        return it if it in ITEM else None

    def sides(self, pose):
        """{LEFT|RIGHT: floor of the segment on that side} at pose."""
        x, y, h = pose
        return {a: f for a, t in ((LEFT, (h + 270) % 360), (RIGHT, (h + 90) % 360))
                if (f := self.floor_ahead((x, y, t))) is not None}


def _pick(rng, xs):
    return xs[int(rng.integers(len(xs)))]


def one(m, pose, kind, rng):
    """(actions, slots) for template `kind` from pose, or None where the map does not allow it here."""
    x, y, h = pose
    if kind in ("face_floor", "face_then_item"):
        by = {}
        for t in data.HEADINGS:
            f = m.floor_ahead((x, y, t))
            if f is not None:
                by.setdefault(f, []).append(t)
        unique = [(f, ts[0]) for f, ts in by.items() if len(ts) == 1]
        if not unique:
            return None
        f, t = _pick(rng, unique)
        acts = _turn(h, t)
        if kind == "face_floor":
            return acts + [STOP], {"F": f}
        got = next(((j, it) for j, p in enumerate(m.corridor((x, y, t))) if (it := m.item(p))), None)  # the first item
        if got is None:
            return None
        return acts + [MOVE] * (got[0] + 1) + [STOP], {"F": f, "I": got[1]}
    if kind == "turn_onto":
        s = m.sides(pose)
        if not s:
            return None
        a = _pick(rng, sorted(s))
        return [a, STOP], {"S": SIDE[a], "F": s[a]}
    ahead = m.corridor(pose)
    if not ahead:
        return None
    if kind in ("to_item", "turn_at_item"):
        j = next((j for j, p in enumerate(ahead) if m.item(p)), None)
        if j is None:
            return None
        acts, it = [MOVE] * (j + 1), m.item(ahead[j])
        if kind == "to_item":
            return acts + [STOP], {"I": it}
        s = m.sides(ahead[j])
        if not s:
            return None
        a = _pick(rng, sorted(s))
        return acts + [a, STOP], {"I": it, "S": SIDE[a]}
    if kind in ("to_floor", "turn_at_floor"):
        here = m.floor_ahead(pose)
        seen = set(m.sides(pose).values())
        for j, p in enumerate(ahead):
            new = {a: f for a, f in m.sides(p).items() if f != here and f not in seen}
            if new:
                a = _pick(rng, sorted(new))
                if sum(f == new[a] for f in m.sides(p).values()) > 1:  # both sides alike: "turn" would be ambiguous
                    return None
                acts = [MOVE] * (j + 1)
                if kind == "to_floor":
                    return acts + [STOP], {"F": new[a], "Fc": here}
                return acts + [a, STOP], {"F": new[a], "S": SIDE[a]}
            seen |= set(m.sides(p).values())
        return None
    if kind == "to_end":
        return [MOVE] * len(ahead) + [STOP], {}
    raise ValueError(f"unknown template {kind!r}")


def episodes(worlds, maps, count, rng):
    """`count` templated episodes on `maps` (the training maps), in data.load_episodes' form."""
    out, kinds = [], sorted(SAY)
    while len(out) < count:
        name = _pick(rng, maps)
        w = worlds[name]
        m = Map(w)
        x, y = w.nodes[int(rng.integers(len(w.nodes)))]
        pose = (x, y, _pick(rng, data.HEADINGS))
        kind = _pick(rng, kinds)
        got = one(m, pose, kind, rng)
        if got is None:
            continue
        acts, slots = got
        words = {"H": _pick(rng, HALL), "H2": _pick(rng, HALL)}
        for k, v in slots.items():
            words[k] = v if k == "S" else _pick(rng, ITEM[v]) if k == "I" else _pick(rng, FLOOR[v])
        text = _pick(rng, SAY[kind]).format(**words)
        goal = pose
        for a in acts:
            goal = w.step(goal, a)
        out.append({"id": f"t{len(out)}-{kind}", "map": name, "text": text,
                    "start": dict(zip(("x", "y", "heading"), pose)), "goal": dict(zip(("x", "y", "heading"), goal)),
                    "actions": [data.ACTIONS[a] for a in acts], "start_pose": pose, "goal_pose": goal, "gold": acts})
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--map", default="grid", choices=data.MAPS)
    ap.add_argument("--count", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    for e in episodes(data.load_worlds(), [a.map], a.count, np.random.default_rng(a.seed)):
        print(f"{e['text']:60s} {e['start_pose']} {' '.join(e['actions'])}")


if __name__ == "__main__":
    main()
