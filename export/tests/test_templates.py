"""Templated episodes: legal gold actions that do what the words say, on SAIL's words only, seeded."""
import numpy as np
import pytest

from export import data, templates
from export.data import LEFT, MOVE, RIGHT, STOP


@pytest.fixture(scope="module")
def worlds():
    return data.load_worlds()


@pytest.fixture(scope="module")
def made(worlds):
    return templates.episodes(worlds, ["grid", "jelly"], 1500, np.random.default_rng(7))


def replay(world, ep):
    poses = data.gold_poses(world, ep)  # raises on a MOVE with no edge ahead
    end = world.step(poses[-1], ep["gold"][-1])
    return poses, end


def test_gold_actions_are_legal_end_in_stop_and_reach_the_goal(worlds, made):
    for e in made:
        assert e["gold"][-1] == STOP and STOP not in e["gold"][:-1], e
        _, end = replay(worlds[e["map"]], e)
        assert end == e["goal_pose"], e
        assert len(e["gold"]) <= data.MAX_STEPS


def test_every_template_is_generated(made):
    kinds = {e["id"].split("-", 1)[1] for e in made}
    assert kinds == set(templates.SAY)


def test_item_sentences_stop_at_the_first_node_holding_the_named_item(worlds, made):
    names = {w: k for k, ws in templates.ITEM.items() for w in ws}
    for e in made:
        kind = e["id"].split("-", 1)[1]
        if kind not in ("to_item", "turn_at_item", "face_then_item"):
            continue
        w = worlds[e["map"]]
        said = next(names[n] for n in sorted(names, key=len, reverse=True) if f" {n}" in f" {e['text']}")
        poses, end = replay(w, e)
        stop_at = end if kind != "turn_at_item" else poses[-1]  # the turn happens at the item
        assert w.items[w.node_index[stop_at[:2]]] == said, e
        passed = [p for p, a in zip(poses, e["gold"]) if a == MOVE][1:]  # nodes moved through before the item
        assert all(w.items[w.node_index[p[:2]]] != said for p in passed), e


def test_face_sentences_end_facing_the_named_floor(worlds, made):
    names = {w: k for k, ws in templates.FLOOR.items() for w in ws}
    for e in made:
        if not e["id"].endswith("-face_floor"):
            continue
        w = worlds[e["map"]]
        said = next(names[n] for n in sorted(names, key=len, reverse=True) if f" {n} " in f" {e['text']} ")
        m = templates.Map(w)
        assert m.floor_ahead(e["goal_pose"]) == said, e
        assert set(e["gold"][:-1]) <= {LEFT, RIGHT}


def test_words_are_all_in_every_folds_training_vocabulary(worlds):
    eps = data.load_episodes()
    for held in data.MAPS:
        train, _, _ = data.splits(eps, held)
        vocab = data.Vocab.build(e["text"] for e in train)
        made = templates.episodes(worlds, [m for m in data.MAPS if m != held], 600, np.random.default_rng(1))
        unknown = {t for e in made for t in data.tokenize(e["text"]) if t not in vocab.index}
        assert not unknown, (held, unknown)


def test_the_same_seed_gives_the_same_episodes(worlds):
    a = templates.episodes(worlds, ["l"], 200, np.random.default_rng(3))
    b = templates.episodes(worlds, ["l"], 200, np.random.default_rng(3))
    c = templates.episodes(worlds, ["l"], 200, np.random.default_rng(4))
    assert [(e["text"], e["start_pose"], e["gold"]) for e in a] == [(e["text"], e["start_pose"], e["gold"]) for e in b]
    assert [e["text"] for e in a] != [e["text"] for e in c]
