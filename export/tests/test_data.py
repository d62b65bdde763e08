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
