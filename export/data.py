"""Data: SAIL worlds and episodes (from `runtime dataset`), tokenizer, vocabulary, splits, world rules,
rendered frames (from `runtime render`). Everything here mirrors runtime/src/{sail,world}.rs."""
import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
MAPS = ["grid", "jelly", "l"]
ACTIONS = ["MOVE", "LEFT", "RIGHT", "STOP"]
MOVE, LEFT, RIGHT, STOP = range(4)
HEADINGS = [0, 90, 180, 270]
VIEWS = ["FRONT", "LEFT", "BACK", "RIGHT"]
MAX_TOKENS = 64
MAX_STEPS = 30
TOKEN_RE = re.compile(r"[a-z0-9]+")


def runtime_bin():
    return Path(os.environ.get("SAILNAV_RUNTIME", ROOT / "target" / "release" / "runtime"))


def runtime(*args, **kw):
    """Runs the Rust runtime with `args` from the repository root; a missing binary is an error that says what to do."""
    exe = runtime_bin()
    if not exe.exists():
        raise SystemExit(f"{exe} is missing: build it with `cargo build --release` (or point SAILNAV_RUNTIME at one)")
    return subprocess.run([str(exe), *map(str, args)], check=True, cwd=ROOT, **kw)


def data_dir():
    d = Path(os.environ.get("SAILNAV_DATA", ROOT / "build" / "data"))
    if not (d / "l.episodes.json").exists():
        runtime("dataset", "--out", d)
    return d


# ---------------------------------------------------------------- tokenizer / vocabulary

def ascii_lower(text):
    return "".join(chr(ord(ch) + 32) if "A" <= ch <= "Z" else ch for ch in text)


def tokenize(text):
    """ASCII-lowercase, tokens = maximal runs of [a-z0-9]."""
    return TOKEN_RE.findall(ascii_lower(text))


class Vocab:
    def __init__(self, words):
        self.words = list(words)
        assert self.words[0] == "<pad>" and self.words[1] == "<unk>"
        self.index = {w: i for i, w in enumerate(self.words)}

    @classmethod
    def build(cls, texts):
        ws = sorted({t for text in texts for t in tokenize(text)})
        return cls(["<pad>", "<unk>"] + ws)

    def encode(self, text):
        ids = [self.index.get(t, 1) for t in tokenize(text)]
        if not 0 < len(ids) <= MAX_TOKENS:
            raise ValueError(f"instruction has {len(ids)} tokens (1..{MAX_TOKENS} allowed): {text!r}")
        return ids

    def __len__(self):
        return len(self.words)

    def to_json(self):
        return {"pad": 0, "unk": 1, "words": self.words}

    @classmethod
    def from_json(cls, obj):
        return cls(obj["words"])


# ---------------------------------------------------------------- worlds

class World:
    def __init__(self, obj):
        self.name = obj["name"]
        self.nodes = [(n["x"], n["y"]) for n in obj["nodes"]]
        self.items = [n["item"] for n in obj["nodes"]]
        self.node_index = {p: i for i, p in enumerate(self.nodes)}
        self.edges = set()
        self.floor, self.wall = {}, {}  # (a, b) -> the segment's floor and wall painting, both directions
        for e in obj["edges"]:
            a, b = e["a"], e["b"]
            for k in ((a, b), (b, a)):
                self.edges.add(k)
                self.floor[k], self.wall[k] = e["floor"], e["wall"]

    def can_move(self, pose):
        return self.ahead(pose) is not None

    def ahead(self, pose):
        x, y, h = pose
        a = self.node_index.get((x, y))
        if a is None:
            return None
        dx, dy = heading_delta(h)
        b = self.node_index.get((x + dx, y + dy))
        if b is None or (a, b) not in self.edges:
            return None
        return (x + dx, y + dy, h)

    def step(self, pose, action):
        x, y, h = pose
        if (x, y) not in self.node_index:
            raise ValueError(f"pose {pose} is not at a node")
        if action == MOVE:
            nxt = self.ahead(pose)
            if nxt is None:
                raise ValueError(f"MOVE from {pose}: no edge ahead")
            return nxt
        if action == LEFT:
            return (x, y, (h + 270) % 360)
        if action == RIGHT:
            return (x, y, (h + 90) % 360)
        return pose


def heading_delta(h):
    return {0: (0, -1), 90: (1, 0), 180: (0, 1), 270: (-1, 0)}[h % 360]


def view_directions(heading):
    """Absolute directions of FRONT, LEFT, BACK, RIGHT for a heading."""
    return [heading % 360, (heading + 270) % 360, (heading + 180) % 360, (heading + 90) % 360]


def load_worlds(d=None):
    d = Path(d) if d else data_dir()
    return {m: World(json.loads((d / f"{m}.world.json").read_text())) for m in MAPS}


def load_episodes(d=None):
    d = Path(d) if d else data_dir()
    out = {}
    for m in MAPS:
        eps = json.loads((d / f"{m}.episodes.json").read_text())
        for e in eps:
            e["start_pose"] = (e["start"]["x"], e["start"]["y"], e["start"]["heading"])
            e["goal_pose"] = (e["goal"]["x"], e["goal"]["y"], e["goal"]["heading"])
            e["gold"] = [ACTIONS.index(a) for a in e["actions"]]
        out[m] = eps
    return out


def gold_poses(world, ep):
    """Pose before each gold action (len = len(gold))."""
    poses, p = [], ep["start_pose"]
    for a in ep["gold"]:
        poses.append(p)
        p = world.step(p, a)
    return poses


def chains(eps):
    """Each sentence joined with the next of its paragraph ("P-k" and "P-k+1") where the first ends where the
    second starts: one episode of both texts, the first's actions without its STOP, then the second's. SAIL's
    sentences are mostly short; these teach the longer routes and the clause after clause that few single
    sentences have. Pairs over MAX_STEPS actions or MAX_TOKENS words are left out."""
    by_id = {(e["map"], e["id"]): e for e in eps}
    out = []
    for a in eps:
        para, k = a["id"].rsplit("-", 1)
        b = by_id.get((a["map"], f"{para}-{int(k) + 1}"))
        if b is None or a["goal_pose"] != b["start_pose"]:
            continue
        text = f"{a['text']} {b['text']}"
        gold = a["gold"][:-1] + b["gold"]
        if len(gold) > MAX_STEPS or len(tokenize(text)) > MAX_TOKENS:
            continue
        out.append({**b, "id": f"{a['id']}+{int(k) + 1}", "text": text, "start": a["start"], "start_pose": a["start_pose"],
                    "actions": [ACTIONS[x] for x in gold], "gold": gold})
    return out


def detour(world, ep, rng):
    """The episode with one wrong action and the way back to its route: at a random step (STOP's included), an
    action other than the gold one (MOVE only where there is an edge), then the fewest actions that rejoin the
    gold route at that step's pose or a later one (fewest in all, the rest of the route counted; ties: the
    earliest), then the gold actions from there. Teacher forcing only ever shows the gold route, so a model has
    never seen what the world looks like one mistake away, nor how to come back (exposure bias).
    "wrong": the wrong action's step (not taught: it is only the next step's previous action); "off": the steps
    off the route, the wrong one and the way back. None when the detour would exceed MAX_STEPS."""
    gold = ep["gold"]
    poses = gold_poses(world, ep)
    t = int(rng.integers(len(gold)))
    choices = [a for a in (MOVE, LEFT, RIGHT) if a != gold[t] and (a != MOVE or world.can_move(poses[t]))]
    wrong = choices[int(rng.integers(len(choices)))]
    start = world.step(poses[t], wrong)
    way = {start: []}  # breadth first: the fewest actions from `start` to every pose
    frontier = [start]
    while frontier:
        nxt = []
        for p in frontier:
            for a in (MOVE, LEFT, RIGHT):
                if a == MOVE and not world.can_move(p):
                    continue
                q = world.step(p, a)
                if q not in way:
                    way[q] = way[p] + [a]
                    nxt.append(q)
        frontier = nxt
    j = min(range(t, len(gold)), key=lambda j: (len(way[poses[j]]) + len(gold) - j, j))
    actions = gold[:t] + [wrong] + way[poses[j]] + gold[j:]
    if len(actions) > MAX_STEPS:
        return None
    return {**ep, "gold": actions, "actions": [ACTIONS[a] for a in actions], "wrong": t,
            "off": list(range(t, t + 1 + len(way[poses[j]])))}


def splits(episodes, heldout):
    """train = the two other maps; dev = first n//2 of heldout (file order); test = the rest."""
    train = [e for m in MAPS if m != heldout for e in episodes[m]]
    h = episodes[heldout]
    n = len(h) // 2
    return train, h[:n], h[n:]


def success(final, goal):
    return tuple(final) == tuple(goal)


def position_success(final, goal):
    return tuple(final[:2]) == tuple(goal[:2])


# ---------------------------------------------------------------- frames

def frames_dir(m, size=64, camera=None, change=None):
    """camera: the seed of a random camera per frame (`render --perturb random`); change: one of the five camera
    changes (`render --perturb dark`, ...); neither for the clean frames."""
    name = m if size == 64 else f"{m}-{size}"
    name += "" if camera is None else f"-camera{camera}"
    name += "" if change is None else f"-{change}"
    return ROOT / "build" / "frames" / name


def render(m, out, size=64, augment=0, seed=0, camera=None, change=None):
    cmd = ["render", "--map", m, "--out", out, "--size", size]
    if augment:
        cmd += ["--augment", augment, "--seed", seed]
    if camera is not None:
        cmd += ["--perturb", "random", "--seed", camera]
    if change is not None:
        cmd += ["--perturb", change]
    runtime(*cmd)


def ensure_rendered(d, make):
    """Folder `d`, made by `make(folder)` unless it holds labels.json already. `make` writes into a folder of this
    process's own beside `d`, renamed to `d` when done: two jobs that need the same frames at once (two trainings
    side by side) each find either nothing or every frame, never one the other is still writing."""
    d = Path(d)
    if (d / "labels.json").exists():
        return d
    tmp = d.with_name(f"{d.name}.part{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        make(tmp)
    except BaseException:  # a failed render leaves nothing behind (its error names what was wrong)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    try:
        tmp.rename(d)
    except OSError:  # d is there and not empty: another job's whole render (kept), or one cut off before its labels
        if (d / "labels.json").exists():
            shutil.rmtree(tmp)
        else:
            shutil.rmtree(d)
            tmp.rename(d)
    return d


def ensure_frames(m, size=64, camera=None, change=None):
    return ensure_rendered(frames_dir(m, size, camera, change),
                           lambda d: render(m, d, size, camera=camera, change=change))


def load_png(path):
    from PIL import Image
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), dtype=np.uint8)


def load_labels(d):
    return json.loads((Path(d) / "labels.json").read_text())
