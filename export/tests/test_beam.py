import math

import numpy as np

from export import data
from export.beam import beam_search

# two nodes joined by one edge along x; start at (0,0) facing +x
WORLD = data.World({"name": "t", "nodes": [{"x": 0, "y": 0, "item": ""}, {"x": 1, "y": 0, "item": ""}],
                    "edges": [{"a": 0, "b": 1, "wall": "", "floor": ""}]})
PROBS = {  # MOVE, LEFT, RIGHT, STOP (not renormalised after masking MOVE)
    (0, 0, 90): [0.5, 0.05, 0.05, 0.4],
    (1, 0, 90): [0.9, 0.3, 0.3, 0.1],   # MOVE illegal here, although most probable
    (1, 0, 0): [0.1, 0.05, 0.05, 0.8],
    (1, 0, 180): [0.1, 0.05, 0.05, 0.8],
}


def fake_score(poses, prevs, hs, cs):
    lp = np.log(np.array([PROBS.get(p, [0.25] * 4) for p in poses], dtype=np.float32))
    return lp, hs, cs


def run(K):
    return beam_search(fake_score, WORLD.can_move, WORLD.step, (0, 0, 90), None, None, K=K)


def test_greedy_known_answer():
    hy = run(1)
    assert [data.ACTIONS[a] for a in hy.actions] == ["MOVE", "LEFT", "STOP"]  # LEFT wins the LEFT/RIGHT tie
    assert hy.finished and hy.pose == (1, 0, 0)
    assert abs(hy.score - math.log(0.5 * 0.3 * 0.8)) < 1e-5


def test_beam_known_answer():
    hy = run(2)
    assert [data.ACTIONS[a] for a in hy.actions] == ["STOP"]
    assert hy.pose == (0, 0, 90) and abs(hy.score - math.log(0.4)) < 1e-6
    assert run(10).actions == [data.STOP]


def test_cut_at_max_steps():
    def never_stop(poses, prevs, hs, cs):
        return np.log(np.array([[0.2, 0.5, 0.29, 0.01]] * len(poses), dtype=np.float32)), hs, cs
    hy = beam_search(never_stop, WORLD.can_move, WORLD.step, (0, 0, 0), None, None, K=1)
    assert len(hy.actions) == 30 and not hy.finished and all(a == data.LEFT for a in hy.actions)
    # K = 3: a STOP costs 4.6 nats more than a LEFT, so two better unfinished paths always outrank it; the answer is
    # the best unfinished hypothesis, cut at 30 actions
    hy = beam_search(never_stop, WORLD.can_move, WORLD.step, (0, 0, 0), None, None, K=3)
    assert len(hy.actions) == 30 and not hy.finished and all(a == data.LEFT for a in hy.actions)


def table_scorer(table, calls):
    """A scorer whose log-probs depend only on the actions so far: each hypothesis's h carries its path."""
    def score(poses, prevs, hs, cs):
        calls.append(len(poses))
        paths = [tuple(h or ()) + ((p,) if p is not None else ()) for h, p in zip(hs, prevs)]
        return np.array([table(p) for p in paths], dtype=np.float32), paths, cs
    return score


def test_the_search_ends_once_the_best_finished_hypothesis_cannot_be_overtaken():
    # the same tables as runtime/src/beam.rs's test of the same name: the two implementations stop alike
    M, L, S = data.MOVE, data.LEFT, data.STOP
    def table(p):
        return {(): [-0.1, -3.0, -3.0, -2.0], (M,): [-3.0, -3.0, -3.0, -0.05]}.get(p, [-1.0] * 4)
    calls = []
    hy = beam_search(table_scorer(table, calls), lambda p: True, lambda p, a: p, (0, 0, 90), None, None, K=4)
    assert len(calls) == 2 and hy.actions == [M, S] and abs(hy.score - (-0.15)) < 1e-6
    # a finished best that only ties an unfinished one does not end it: round 3, not round 2
    def tie(p):
        return {(): [-1.0, -1.0, -9.0, -9.0], (M,): [-9.0, -9.0, -9.0, -1.0], (L,): [-1.0, -9.0, -9.0, -9.0]}.get(p, [-1.0] * 4)
    calls = []
    hy = beam_search(table_scorer(tie, calls), lambda p: True, lambda p, a: p, (0, 0, 90), None, None, K=2)
    assert len(calls) == 3 and hy.actions == [M, S]
