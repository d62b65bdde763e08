import pytest

from export import data


def test_split_sizes(episodes):
    sizes = {m: len(episodes[m]) for m in data.MAPS}
    assert sizes == {"grid": 874, "jelly": 1293, "l": 1070}
    expect = {"grid": (437, 437), "jelly": (646, 647), "l": (535, 535)}
    for m in data.MAPS:
        train, dev, test = data.splits(episodes, m)
        assert (len(dev), len(test)) == expect[m]
        assert len(train) == sum(sizes.values()) - sizes[m]
        assert dev + test == episodes[m] and all(e["map"] != m for e in train)


def test_tokenizer_and_vocab(episodes):
    assert data.tokenize("Go to the SOFA, then turn-left; 2x É") == ["go", "to", "the", "sofa", "then", "turn",
                                                                    "left", "2x"]
    train, dev, test = data.splits(episodes, "jelly")
    v = data.Vocab.build(e["text"] for e in train)
    assert v.words[:2] == ["<pad>", "<unk>"] and v.words[2:] == sorted(v.words[2:])
    for e in train + dev + test:
        ids = v.encode(e["text"])
        assert 1 <= len(ids) <= data.MAX_TOKENS
    assert v.encode("zzzunseen sofa")[0] == 1


def test_gold_actions_replay(episodes):
    worlds = data.load_worlds()
    for m in data.MAPS:
        for e in episodes[m]:
            p = e["start_pose"]
            for a in e["gold"]:
                if a == data.MOVE:
                    assert worlds[m].can_move(p)
                p = worlds[m].step(p, a)
            assert p == e["goal_pose"] and e["gold"][-1] == data.STOP


def test_chains_join_a_paragraphs_consecutive_sentences_into_one_route(episodes):
    worlds = data.load_worlds()
    eps = [e for m in data.MAPS for e in episodes[m]]
    by_id = {(e["map"], e["id"]): e for e in eps}
    got = data.chains(eps)
    assert len(got) > len(eps) // 2  # most sentences have a next one that starts where they end
    for c in got:
        first, k = c["id"].split("+")
        a = by_id[(c["map"], first)]
        b = by_id[(c["map"], f"{first.rsplit('-', 1)[0]}-{k}")]
        assert int(k) == int(first.rsplit("-", 1)[1]) + 1
        assert c["text"] == f"{a['text']} {b['text']}"
        assert c["gold"] == a["gold"][:-1] + b["gold"] and c["gold"].count(data.STOP) == 1
        p = c["start_pose"]
        assert p == a["start_pose"]
        for x in c["gold"]:
            p = worlds[c["map"]].step(p, x)
        assert p == c["goal_pose"] == b["goal_pose"]
        assert len(c["gold"]) <= data.MAX_STEPS and len(data.tokenize(c["text"])) <= data.MAX_TOKENS
    # a pair whose first sentence does not end where the next starts is not joined
    a, b = dict(eps[0]), dict(by_id[(eps[0]["map"], "2-2")])
    b["start_pose"] = (99, 99, 0)
    assert [c["id"] for c in data.chains([a, b])] == []


def test_a_detour_takes_one_wrong_action_then_the_fewest_back_to_the_route(episodes):
    import numpy as np
    worlds = data.load_worlds()
    rng = np.random.default_rng(3)
    eps = [e for m in data.MAPS for e in episodes[m][:150]]
    made = 0
    for e in eps:
        d = data.detour(worlds[e["map"]], e, rng)
        if d is None:
            continue
        made += 1
        w, off, gold = d["wrong"], d["off"], e["gold"]
        assert d["gold"][:w] == gold[:w] and d["gold"][w] != gold[w]
        assert off[0] == w and off == list(range(w, w + len(off)))
        assert d["gold"][w] != data.STOP and data.STOP not in d["gold"][w:off[-1] + 1]
        p = d["start_pose"]
        poses = []
        for a in d["gold"]:  # every action legal, and the route still ends at the goal, with one STOP
            poses.append(p)
            if a == data.MOVE:
                assert worlds[e["map"]].can_move(p)
            p = worlds[e["map"]].step(p, a)
        assert p == e["goal_pose"] and d["gold"].count(data.STOP) == 1 and len(d["gold"]) <= data.MAX_STEPS
        # after the way back, the rest is the gold route's own tail from a pose of the route at or after the mistake
        back = off[-1] + 1
        j = len(gold) - (len(d["gold"]) - back)
        assert j >= w and d["gold"][back:] == gold[j:] and poses[back] == data.gold_poses(worlds[e["map"]], e)[j]
        # the fewest actions in all: no pose of the route from the mistake's step on is reachable with fewer
        # actions, the rest of the route counted (distances by a breadth-first search of its own)
        route = data.gold_poses(worlds[e["map"]], e)
        world = worlds[e["map"]]
        dist, frontier = {poses[w + 1]: 0}, [poses[w + 1]]
        while frontier:
            nxt = []
            for p in frontier:
                for a in (data.MOVE, data.LEFT, data.RIGHT):
                    q = world.step(p, a) if a != data.MOVE or world.can_move(p) else p
                    if q not in dist:
                        dist[q] = dist[p] + 1
                        nxt.append(q)
            frontier = nxt
        best = min(dist[route[k]] + len(gold) - k for k in range(w, len(gold)))
        assert len(off) - 1 + len(gold) - j == best
    assert made > 0.9 * len(eps)
    # the same generator gives the same detours
    a = [data.detour(worlds[e["map"]], e, np.random.default_rng(5)) for e in eps[:20]]
    b = [data.detour(worlds[e["map"]], e, np.random.default_rng(5)) for e in eps[:20]]
    assert a == b


def test_the_breakdowns_interval_is_paired_over_episodes_and_narrows_with_more_of_them():
    import numpy as np
    from export import breakdown
    rng = np.random.default_rng(1)
    base = rng.random((3, 400)) < 0.6
    assert breakdown.paired_interval(base, base) == (0.0, 0.0, 0.0)  # the same outcomes: no difference, no spread
    rest = base.copy()
    rest[:, :40] = True  # 40 of 400 episodes won by every other model
    diff, lo, hi = breakdown.paired_interval(base, rest)
    assert abs(diff - 100 * (rest.mean() - base.mean())) < 1e-9 and lo < diff < hi
    # four times the episodes with the same pattern: about half the width
    big_base, big_rest = np.tile(base, 4), np.tile(rest, 4)
    d4, lo4, hi4 = breakdown.paired_interval(big_base, big_rest)
    assert abs(d4 - diff) < 1e-9 and 0.4 < (hi4 - lo4) / (hi - lo) < 0.6


def test_breakdown_bins_a_sentence_by_entity_words_length_and_gold_actions():
    import numpy as np
    from export import breakdown
    assert breakdown.kinds("go forward twice", 2) == {"entity words": "0", "words": "<=6", "gold actions": "<=3"}
    assert breakdown.kinds("walk to the sofa on the blue hall then turn left", 4) == \
        {"entity words": "2+", "words": "7-12", "gold actions": "4-7"}
    assert breakdown.kinds(" ".join(["the lamp"] + ["go"] * 12), 8)["words"] == "13+"
    test = [{"text": "go to the lamp", "gold": [0, 0]}, {"text": "turn left", "gold": [1, 3]}]
    base = np.array([[True, True], [True, False]])
    rest = np.array([[False, True], [False, True]])
    lines = breakdown.table(base, rest, test)
    assert lines[0].startswith("all: 2 episodes, baseline 75.00, others 50.00 (-25.00; 95 % interval over the episodes")
    assert any("entity words 1" in l and "baseline 100.00, others   0.00" in l for l in lines)
    assert lines[-1].endswith("every other fails: 1; the baseline's all fail and every other succeeds: 0; all fail: 0")


def test_a_missing_runtime_binary_is_an_error_that_names_it_and_says_how_to_build_it(tmp_path, monkeypatch):
    missing = tmp_path / "no-such-runtime"
    monkeypatch.setenv("SAILNAV_RUNTIME", str(missing))
    monkeypatch.setenv("SAILNAV_DATA", str(tmp_path / "data"))  # empty: data_dir must build the dataset
    with pytest.raises(SystemExit) as e:
        data.data_dir()
    assert str(missing) in str(e.value) and "cargo build --release" in str(e.value)


def test_a_render_is_seen_whole_or_not_at_all(tmp_path):
    made = []

    def make(d):
        made.append(d)
        d.mkdir()
        (d / "a.png").write_bytes(b"frame")
        (d / "labels.json").write_text("{}")

    d = tmp_path / "grid-tint"
    d.mkdir()
    (d / "a.png").write_bytes(b"half")  # a render cut off before its labels: redone
    assert data.ensure_rendered(d, make) == d and (d / "a.png").read_bytes() == b"frame"
    assert made[0] != d  # written beside d, then renamed
    data.ensure_rendered(d, make)
    assert len(made) == 1  # complete: not made again

    def beaten(out):  # another job finishes the same folder while this one renders: its frames are kept
        make(out)
        (out / "a.png").write_bytes(b"ours")
        e.mkdir()
        (e / "a.png").write_bytes(b"theirs")
        (e / "labels.json").write_text("{}")

    e = tmp_path / "jelly-tint"
    data.ensure_rendered(e, beaten)
    assert (e / "a.png").read_bytes() == b"theirs"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grid-tint", "jelly-tint"]

    def fails(out):
        out.mkdir()
        (out / "a.png").write_bytes(b"half")
        raise SystemExit("runtime render failed")

    with pytest.raises(SystemExit, match="render failed"):
        data.ensure_rendered(tmp_path / "l-tint", fails)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grid-tint", "jelly-tint"]
