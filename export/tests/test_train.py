import json
from pathlib import Path

import pytest
import numpy as np
import torch

from export import agent, data, train
from export.model import Navigator, load_navigator

SHIPPED = train.Backbone("patch", 800, warm=0.5, seed=1)  # the shipped vg models' backbone (RESULTS, 28th session)


def test_two_epoch_smoke_training_lowers_loss(tmp_path, episodes):
    _, _, _, _, _, state, _, _ = train.train_nav("lo", "jelly", epochs=2, patience=5, batch=8, max_train=24,
                                                 out_dir=tmp_path, quiet=True)
    h = state["history"]
    assert len(h) == 2 and h[1]["loss"] < h[0]["loss"]


def test_ema_keeps_an_average_that_is_selected_saved_and_resumed(tmp_path, episodes):
    kw = dict(patience=5, batch=8, max_train=24, out_dir=tmp_path, quiet=True, ema=0.9, name="ema")
    shadow, *_, state, _, out = train.train_nav("lo", "jelly", epochs=1, **kw)
    assert state["updates"] == 3  # 24 sentences in batches of 8
    last = torch.load(out / "last.pt", weights_only=False)
    live, avg = last["model"], last["ema"]
    # The average trails the live weights; the first epoch is always the best so far, and best.pt
    # holds the average, which is what train_nav returns.
    assert any(not torch.equal(live[k], avg[k]) for k in live)
    best = torch.load(out / "best.pt", weights_only=False)["model"]
    assert all(torch.equal(best[k], avg[k]) and torch.equal(shadow.state_dict()[k], avg[k]) for k in avg)
    # Resuming for two more epochs continues the stored average.
    shadow3, *_, state3, _, _ = train.train_nav("lo", "jelly", epochs=3, **kw)
    assert state3["epoch"] == 3 and state3["updates"] == 9
    assert any(not torch.equal(shadow3.state_dict()[k], avg[k]) for k in avg)


def test_vg_smoke_steps_lower_loss(episodes):
    torch.manual_seed(0)
    worlds = data.load_worlds()
    rng = np.random.default_rng(0)
    feats = agent.Features({m: rng.standard_normal((len(worlds[m].nodes), 4, 16)).astype(np.float32)
                            for m in data.MAPS}, worlds)
    eps = episodes["grid"][:16]
    vocab = data.Vocab.build(e["text"] for e in eps)
    model = Navigator("vg", len(vocab), 16)
    opt = torch.optim.Adam(model.parameters())
    losses = []
    for _ in range(2):
        loss = train.nav_loss(model, vocab, worlds, feats, eps)
        opt.zero_grad(); loss.backward(); opt.step()
        losses.append(loss.item())
    assert losses[1] < losses[0]


def test_entity_swap_moves_feature_evidence_and_words_together():
    worlds = {}
    rng = np.random.default_rng(3)
    cols = train.label_columns()
    t = np.zeros((2, 4, len(cols)), np.float32)
    sofa = cols.index(("item_here", "item", "sofa"))
    t[0, 0, sofa] = 1.0
    blue = cols.index(("floor_ahead2", "floor", "blue"))
    t[1, 2, blue] = 1.0
    sw = train.EntitySwap(rng)
    f = sw.features(agent.Features({"grid": t}, worlds, cols))
    new_item, new_floor = sw.perm["item"]["sofa"], sw.perm["floor"]["blue"]
    assert f.table["grid"][0, 0, cols.index(("item_here", "item", new_item))] == 1.0
    assert f.table["grid"][1, 2, cols.index(("floor_ahead2", "floor", new_floor))] == 1.0
    assert f.table["grid"].sum() == 2.0  # a permutation: nothing created or lost
    words = data.tokenize(sw.text("walk past the sofa to the blue hall", rng))
    assert "sofa" not in words or new_item == "sofa"
    assert any(train.LEXICON.get(w) == ("item", new_item) for w in words)
    assert any(train.LEXICON.get(w) == ("floor", new_floor) for w in words)
    assert words[:3] == ["walk", "past", "the"] and words[-1] == "hall"


def test_entity_swap_keeps_a_colour_that_describes_an_item_and_merges_multiword_names():
    sw = train.EntitySwap(np.random.default_rng(0))
    rng = np.random.default_rng(1)
    words = data.tokenize(sw.text("the black easel on the red brick", rng))
    assert words[:2] == ["the", "black"]  # "black easel": black describes the easel
    assert train.LEXICON[words[2]] == ("item", sw.perm["item"]["easel"])
    rest = words[words.index("on") + 2:]
    assert {train.LEXICON[w] for w in rest} == {("floor", sw.perm["floor"]["brick"])}  # "red brick": one floor


def test_entity_swap_refuses_features_without_named_columns():
    sw = train.EntitySwap(np.random.default_rng(0))
    with pytest.raises(ValueError, match="label-class features"):
        sw.features(agent.Features({"grid": np.zeros((1, 4, 8), np.float32)}, {}))


def test_oracle_visible_labels_say_which_view_shows_the_item():
    worlds = data.load_worlds()
    here, vis = train.oracle_features(worlds), train.oracle_features(worlds, train.PERCEPTION_HEADS)
    cols_here, cols_vis = train.label_columns(), train.label_columns(train.PERCEPTION_HEADS)
    assert len(cols_here) == len(cols_vis)
    item = lambda cols, head: [i for i, c in enumerate(cols) if c[0] == head]
    for m in data.MAPS:
        h, v = here.table[m][:, :, item(cols_here, "item_here")], vis.table[m][:, :, item(cols_vis, "item_visible")]
        assert (h == h[:, :1]).all(), "item_here is one label for the four views of a node"
        assert (v != v[:, :1]).any(axis=(1, 2)).sum() > 0, f"{m}: no node shows its item in some views only"
        # The other heads are the same columns with the same values.
        rest = [i for i, c in enumerate(cols_here) if c[0] != "item_here"]
        assert np.array_equal(here.table[m][:, :, rest], vis.table[m][:, :, rest])


def _random_features(worlds, dim=16, seed=0):
    rng = np.random.default_rng(seed)
    return agent.Features({m: rng.standard_normal((len(worlds[m].nodes), 4, dim)).astype(np.float32)
                           for m in data.MAPS}, worlds)


def _kl_to_teachers(student, teachers, vocab, worlds, feats, eps):
    with torch.no_grad():
        tok, mask = train.encode_batch(vocab, eps)
        u, hd, pa, tgt = train.step_batch(eps, worlds, feats, "vg")
        lps = torch.stack([t.teacher_forcing(tok, mask, u, hd, pa) for t in teachers])
        target = torch.logsumexp(lps, 0) - np.log(len(teachers))
        lp = student.teacher_forcing(tok, mask, u, hd, pa)
        kl = (target.exp() * (target - lp)).sum(-1)
        return kl[tgt != -100].mean().item()


def test_distillation_pulls_the_student_to_the_teachers_mean_and_weight_zero_is_the_plain_loss(episodes):
    torch.manual_seed(0)
    worlds = data.load_worlds()
    feats = _random_features(worlds)
    eps = episodes["grid"][:16]
    vocab = data.Vocab.build(e["text"] for e in eps)
    teachers = [Navigator("vg", len(vocab), 16).eval().requires_grad_(False) for _ in range(2)]
    student = Navigator("vg", len(vocab), 16)
    plain = train.nav_loss(student, vocab, worlds, feats, eps)
    assert torch.equal(train.nav_loss(student, vocab, worlds, feats, eps, teachers=[(t, None) for t in teachers], distill=0.0), plain)
    before = _kl_to_teachers(student, teachers, vocab, worlds, feats, eps)
    opt = torch.optim.Adam(student.parameters(), lr=1e-2)
    for _ in range(40):  # the gold actions have weight 0: only the teachers teach
        loss = train.nav_loss(student, vocab, worlds, feats, eps, teachers=[(t, None) for t in teachers], distill=1.0)
        opt.zero_grad(); loss.backward(); opt.step()
    after = _kl_to_teachers(student, teachers, vocab, worlds, feats, eps)
    assert after < 0.3 * before, (before, after)


def test_load_teachers_names_what_is_missing_or_mismatched(tmp_path, episodes):
    vocab = data.Vocab.build(e["text"] for e in episodes["grid"][:16])
    with pytest.raises(SystemExit, match=r"no trained seed .*cfg-grid-s\*/final\.pt.*export\.sweep run cfg"):
        train.load_teachers(["cfg"], "grid", vocab, runs=tmp_path)
    other = data.Vocab.build(e["text"] for e in episodes["jelly"][:16])
    (tmp_path / "cfg-grid-s1").mkdir()
    torch.save({"vocab": other.words, "kind": "lo", "feat_dim": 0, "model": Navigator("lo", len(other)).state_dict()},
               tmp_path / "cfg-grid-s1" / "final.pt")
    with pytest.raises(SystemExit, match=r"cfg-grid-s1/final\.pt was trained with another vocabulary"):
        train.load_teachers(["cfg"], "grid", vocab, runs=tmp_path)


def test_teachers_pool_the_seeds_of_every_named_configuration(tmp_path, episodes):
    vocab = data.Vocab.build(e["text"] for e in episodes["grid"][:16])
    for run in ("a-grid-s1", "a-grid-s2", "b-grid-s1", "a-jelly-s1"):
        (tmp_path / run).mkdir()
        torch.save({"vocab": vocab.words, "kind": "lo", "feat_dim": 0,
                    "model": Navigator("lo", len(vocab)).state_dict()}, tmp_path / run / "final.pt")
    models, paths = train.load_teachers(["a", "b"], "grid", vocab, runs=tmp_path)
    assert [Path(p).parent.name for p in paths] == ["a-grid-s1", "a-grid-s2", "b-grid-s1"]
    assert len(models) == 3 and not any(p.requires_grad for m, _ in models for p in m.parameters())
    with pytest.raises(SystemExit, match=r"^c: no trained seed"):
        train.load_teachers(["a", "c"], "grid", vocab, runs=tmp_path)


def test_an_ensemble_decides_by_the_mean_of_its_agents_probabilities(episodes):
    torch.manual_seed(0)
    worlds = data.load_worlds()
    feats = _random_features(worlds)
    eps = episodes["grid"][:6]
    vocab = data.Vocab.build(e["text"] for e in eps)
    a, b = (agent.Agent(Navigator("vg", len(vocab), 16), vocab, worlds, feats) for _ in range(2))
    # One agent twice is that agent: the same answers, to the float.
    for ep in eps:
        one, two = a.run(ep, 3), agent.Ensemble([a, a]).run(ep, 3)
        assert one.actions == two.actions and abs(float(one.score) - float(two.score)) < 1e-5
    # Two agents: the greedy answer's score is the sum of log mean probabilities of the actions taken.
    ep = eps[0]
    hy = agent.Ensemble([a, b]).run(ep, 1)
    ta, tb = a.teacher(dict(ep, gold=hy.actions)), b.teacher(dict(ep, gold=hy.actions))
    expect = sum(np.log((np.exp(x[act]) + np.exp(y[act])) / 2) for x, y, act in zip(ta, tb, hy.actions))
    assert abs(float(hy.score) - expect) < 1e-4


def test_a_perception_backbone_is_named_by_its_cnn_and_worlds_and_ensembles_do_not_mix_them():
    from export import sweep
    B = train.Backbone
    assert train.perception_files(B("patch"))[0].name == "perception-patch.pt"  # the shipped one keeps its name
    assert train.perception_files(B("patch", 800))[1].name == "perception-patch-n800-features.npz"
    assert train.perception_files(B("compact", 800))[0].name == "perception-n800.pt"
    assert train.perception_files(B("patch", 800, 0.3))[0].name == "perception-patch-n800-x30.pt"
    assert train.perception_files(B("patch", 800, warm=0.5, seed=1))[0].name == "perception-patch-n800-w50-s1.pt"
    assert sweep.feature_of("px-patch800-swap-md-nohead") == ("vg", "perception", B("patch", 800))
    assert sweep.feature_of("px-patch-swap-md-nohead") == ("vg", "perception", B("patch", 400))
    assert sweep.feature_of("px-patch800x30-swap-md-nohead-kdvl-ch") == ("vg", "perception", B("patch", 800, 0.3))
    assert sweep.feature_of("px-patch800c1-swap-md-nohead-kdvl-ch") == ("vg", "perception", B("patch", 800, seed=1))
    assert sweep.feature_of("px-patch800w50-swap-md-nohead-kdvl-ch") == ("vg", "perception",
                                                                         B("patch", 800, warm=0.5, seed=1))
    with pytest.raises(SystemExit, match="read different features"):
        sweep.ensemble(["px-patch-swap-md-nohead", "px-patch800-swap-md-nohead"])
    # a run's record names the backbone it read, so its teachers and ensembles read the same tables
    assert train.feature_spec({"kind": "vg", "features": "perception", "cnn": "patch", "perception_worlds": 800,
                               "overexpose": 0.3}) == ("perception", B("patch", 800, 0.3))
    assert train.feature_spec({"kind": "vg", "features": "perception", "cnn": "patch"}) == ("perception", B("patch"))
    # and a config records only what differs from the defaults, so the runs recorded before an option read the same
    b = B("patch", 800, warm=0.5, seed=1)
    assert b.config() == {"cnn": "patch", "perception_worlds": 800, "warm": 0.5, "perception_seed": 1}
    assert B("patch").config() == {"cnn": "patch"} and train.Backbone.of(b.config()) == b
    assert b.command() == "python -m export.train perception --cnn patch --perception-worlds 800 --warm 0.5 " \
                          "--perception-seed 1"


def test_warmed_frames_move_red_and_blue_apart_by_one_draw_per_frame():
    g = torch.Generator().manual_seed(0)
    x = np.random.default_rng(0).integers(40, 200, (64, 4, 4, 3)).astype(np.uint8)
    y = train.warmed(x, g)
    assert y.dtype == np.uint8 and y.shape == x.shape
    assert np.array_equal(y[..., 1], x[..., 1])  # green is untouched
    gain = y.astype(float) / x  # per frame: R x (1 + w), B x (1 - w), one w for all its pixels (to rounding)
    w_r, w_b = gain[..., 0].reshape(64, -1) - 1, 1 - gain[..., 2].reshape(64, -1)
    assert np.all(np.ptp(w_r, axis=1) < 0.03) and np.all(np.abs(w_r.mean(1) - w_b.mean(1)) < 0.02)
    w = w_r.mean(1)
    assert np.all(np.abs(w) <= train.WARM + 0.01) and w.min() < -0.1 and w.max() > 0.1  # both ways, up to WARM


def test_pretraining_a_warm_backbone_writes_it_under_its_name_with_how_it_was_made(tmp_path, monkeypatch):
    """One epoch on three tiny generated worlds: the checkpoint and tables land where Backbone names them, its
    record and weights text say the views were warmed, and its worlds are the seed's own (seed + 1)."""
    monkeypatch.setattr(train, "TRAIN_DIR", tmp_path)
    monkeypatch.setattr(train, "WORLDS_DIR", tmp_path / "worlds")
    b = train.Backbone("patch", 3, warm=0.5, seed=2)
    rec = train.pretrain_perception(b, views=4, epochs=1, batch=4)
    ck_path, table_path = train.perception_files(b)
    assert ck_path.name == "perception-patch-n3-w50-s2.pt" and ck_path.exists() and table_path.exists()
    ck = torch.load(ck_path, weights_only=False)
    assert rec["worlds"] == "s3-n3-v4" and rec["seed"] == 2 and rec["frames"] == 12
    assert rec["warm"] == train.WARM and rec["warm_share"] == 0.5 and "overexpose" not in rec
    assert ck["cnn"] == "patch" and "50 % of the views warmed or cooled" in ck["weights"]
    assert set(np.load(table_path).files) == set(data.MAPS)


def test_overexposed_frames_clip_their_highlights_and_keep_their_order():
    g = torch.Generator().manual_seed(0)
    x = np.tile(np.arange(0, 256, 5, dtype=np.uint8), (2, 4, 1))[..., None].repeat(3, -1)[:, :, :48]  # [2, 4, 48, 3]
    y = train.overexposed(x, g)
    assert y.dtype == np.uint8 and y.shape == x.shape
    (g0, g1), (o0, o1) = train.OVEREXPOSURE
    for a, b in zip(x, y):
        a, b = a.astype(int), b.astype(int)
        assert (b >= a).all()  # never darker: gain >= 1, offset >= 0
        assert (np.diff(b[0, :, 0]) >= 0).all()  # monotone in the input
        assert b.max() == 255  # the highlights clip
        lo = np.floor(a * g0 + o0 + 0.5 - 1e-6).clip(0, 255)
        hi = np.floor(a * g1 + o1 + 0.5 + 1e-6).clip(0, 255)
        assert ((b >= lo) & (b <= hi)).all()
    assert not np.array_equal(y[0], y[1])  # one draw per frame


def test_a_shipped_perception_model_converts_back_to_training_form_with_the_same_function():
    from export.export import perception_to_compact
    from export.model import Perception, load_navigator
    ck = train.shipped(data.ROOT / "models" / "vg-grid")
    assert ck["arch"] == "perception" and ck["feat_dim"] == sum(ck["head_sizes"]) and "classes" not in ck
    net = Perception(ck["head_sizes"], kernel=2).eval()
    net.load_state_dict(ck["backbone"])  # strict: every key of the CNN and of the label classifiers
    nav = load_navigator(ck)
    ref = torch.load(data.ROOT / "models" / "vg-grid" / "reference.pt", map_location="cpu", weights_only=False)
    shipped = load_navigator(ref)
    images = torch.randn(8, 3, 64, 64)
    with torch.no_grad():  # posteriors into the training head == CNN features into the shipped PerceptionHead
        a = nav.head(net(images).reshape(2, -1))
        b = shipped.head(net.cnn(images).reshape(2, -1))
    assert torch.allclose(a, b, atol=1e-5), (a - b).abs().max()
    # and back again: the exporter's conversion gives the shipped weights exactly
    again = perception_to_compact(ck)
    assert again["model"].keys() == ref["model"].keys()
    assert all(torch.equal(again["model"][k], ref["model"][k]) for k in ref["model"])
    assert all(torch.equal(again["backbone"][k], ref["backbone"][k]) for k in ref["backbone"])


def test_shipped_models_are_teachers_and_a_language_only_teacher_reads_the_words_as_written(episodes):
    vocab = data.Vocab.build(e["text"] for e in data.splits(data.load_episodes(), "grid")[0])
    models, paths = train.load_teachers(["models/vg", "models/lo"], "grid", vocab,
                                        student=("perception", SHIPPED))
    assert [p.split(" (sha256 ")[0] for p in paths] == ["models/vg-grid/reference.pt", "models/lo-grid/reference.pt"]
    assert all(len(p.split(" (sha256 ")[1]) == 17 for p in paths)  # 16 hex digits and the bracket
    assert [m.kind for m, _ in models] == ["vg", "lo"]
    assert [f for _, f in models] == [None, None]  # the student reads the features the vg teacher read
    with pytest.raises(SystemExit, match=r"models/nope-grid/reference\.pt is missing"):
        train.load_teachers(["models/nope"], "grid", vocab)

    class Spy(torch.nn.Module):  # a teacher that records the tokens it is given
        def __init__(self, kind):
            super().__init__()
            self.kind, self.seen = kind, []

        def teacher_forcing(self, tok, mask, u, hd, pa):
            self.seen.append(tok.clone())
            return torch.log_softmax(torch.zeros(*pa.shape), -1)

    worlds = data.load_worlds()
    feats = train.oracle_features(worlds)
    eps = [e for e in episodes["jelly"] if any(w in train.LEXICON for w in data.tokenize(e["text"]))][:16]
    student = Navigator("vg", len(vocab), feats.table["grid"].shape[-1])
    vg, lo = Spy("vg"), Spy("lo")
    rng = np.random.default_rng(0)
    train.nav_loss(student, vocab, worlds, feats, eps, rng=rng, swap=1.0, teachers=[(vg, None), (lo, None)], distill=0.5)
    as_written = train.encode_batch(vocab, eps)[0]
    assert torch.equal(lo.seen[0], as_written)
    assert not torch.equal(vg.seen[0], as_written)  # the vg teacher reads the swapped words, as the student does


class _FeatureSpy(torch.nn.Module):  # a grounded teacher that records the features it is given
    kind = "vg"

    def __init__(self):
        super().__init__()
        self.seen = []

    def teacher_forcing(self, tok, mask, u, hd, pa):
        self.seen.append(u.clone())
        return torch.log_softmax(torch.zeros(*pa.shape), -1)


def test_a_teacher_that_saw_other_features_reads_its_own_swapped_as_the_students(episodes, tmp_path, monkeypatch):
    """An oracle student taught by the shipped pixel model: the teacher reads its perception posteriors, under
    the same entity swap as the student's labels and words."""
    monkeypatch.setattr(train, "TRAIN_DIR", tmp_path)  # a fresh checkout has no backbone tables: restore them
    train.restore_perception(data.ROOT / "models" / "vg-grid")
    vocab = data.Vocab.build(e["text"] for e in data.splits(data.load_episodes(), "grid")[0])
    worlds = data.load_worlds()
    student_spec = ("oracle", train.Backbone())
    models, paths = train.load_teachers(["models/vg@HEAD", "models/lo"], "grid", vocab, worlds=worlds,
                                        student=student_spec)
    assert paths[0].startswith("models/vg-grid/reference.pt@HEAD (sha256 ")
    (vg, tf), (lo, lf) = models
    assert lf is None and tf is not None
    (_, own), _ = train.load_teachers(["models/vg", "models/lo"], "grid", vocab, worlds=worlds, student=None)
    assert own is not None  # a language-only student: the vg teacher reads its own features too
    pixels = train.load_features("grid", worlds, "perception", SHIPPED)
    assert all(np.array_equal(tf.table[m], pixels.table[m]) for m in data.MAPS)
    with pytest.raises(SystemExit, match=r"models/vg-grid/reference\.pt at commit nope"):
        train.load_teachers(["models/vg@nope"], "grid", vocab)

    feats = train.oracle_features(worlds)
    eps = [e for e in episodes["jelly"] if any(w in train.LEXICON for w in data.tokenize(e["text"]))][:8]
    student = Navigator("vg", len(vocab), feats.table["grid"].shape[-1])
    spy = _FeatureSpy()
    train.nav_loss(student, vocab, worlds, feats, eps, rng=np.random.default_rng(0), swap=1.0,
                   teachers=[(spy, tf)], distill=0.5)
    rng = np.random.default_rng(0)  # the same draws: the swap decision, the swap, the words
    rng.random()
    sw = train.EntitySwap(rng)
    swapped = [dict(e, text=sw.text(e["text"], rng)) for e in eps]
    assert torch.equal(spy.seen[0], train.step_batch(swapped, worlds, sw.features(tf), "vg")[0])
    assert not torch.equal(spy.seen[0], train.step_batch(eps, worlds, tf, "vg")[0])
    clean_spy = _FeatureSpy()  # teacher_feats (the clean table in a camera batch) stands in for "the student's"
    train.nav_loss(student, vocab, worlds, feats, eps, rng=np.random.default_rng(0), swap=1.0,
                   teachers=[(clean_spy, None)], distill=0.5, teacher_feats=tf)
    assert torch.equal(clean_spy.seen[0], spy.seen[0])


def test_an_ensemble_of_shipped_models_mixes_kinds_and_names_an_unknown_prefix():
    from export import sweep
    assert all(train.feature_spec(json.loads((data.ROOT / "models" / f"vg-{m}" / "training.json").read_text())
                                  ["config"]) == ("perception", SHIPPED) for m in data.MAPS)
    assert sweep.feature_of("models/vg") == ("vg", "perception", SHIPPED)
    assert sweep.feature_of("models/vg@7c7ef63") == ("vg", "perception", train.Backbone("patch", 400))
    assert sweep.feature_of("models/lo") == ("lo", None, None)
    assert sweep.feature_of("lo-kd") == ("lo", None, None)
    with pytest.raises(SystemExit, match=r"models/nope-grid/training\.json is missing"):
        sweep.feature_of("models/nope")
    with pytest.raises(SystemExit, match=r"unknown configuration 'nope'"):
        sweep.feature_of("nope")


def test_restoring_the_shipped_perception_backbone_gives_the_recognition_pretraining_recorded(tmp_path, monkeypatch):
    monkeypatch.setattr(train, "TRAIN_DIR", tmp_path)
    rec = train.restore_perception(data.ROOT / "models" / "vg-grid")  # refuses a backbone that recognises otherwise
    pretrained = json.loads((data.ROOT / "models" / "vg-grid" / "training.json").read_text())["backbone"]
    # how it was made travels on
    assert rec == pretrained and rec["worlds"] == "s2-n800-v60" and rec["frames"] == 48000 and rec["seed"] == 1
    ck_path, table_path = train.perception_files(SHIPPED)
    assert ck_path.parent == tmp_path and ck_path.exists()
    weights = torch.load(ck_path, weights_only=False)["weights"]
    assert weights.startswith("trained on 800 generated worlds") and "50 % of the views warmed or cooled" in weights
    feats = train.load_features("grid", data.load_worlds(), "perception", SHIPPED)
    assert feats.table["grid"].shape[-1] == sum(rec["head_sizes"])
    with pytest.raises(SystemExit, match=r"lo-grid has no perception backbone"):
        train.restore_perception(data.ROOT / "models" / "lo-grid")


@pytest.mark.parametrize("kept", [train.Backbone("patch", 800), train.Backbone("patch", 800, seed=1),
                                  train.Backbone("patch", 800, warm=0.5, seed=1)], ids=lambda b: b.command())
def test_each_kept_800_world_backbone_is_what_its_name_says_and_gives_its_kept_tables(kept, tmp_path, monkeypatch):
    """export/backbones/ stands in for build/train/ on another machine: its tables must be the backbone's own, and
    its record must say it was trained as the Backbone that reads it by name."""
    monkeypatch.setattr(train, "TRAIN_DIR", tmp_path)
    ck_path, table_path = train.kept_perception_files(kept)
    assert ck_path.parent == data.ROOT / "export" / "backbones"
    ck = torch.load(ck_path, weights_only=False)
    rec = ck["record"]
    assert rec["worlds"] == f"s{kept.seed + 1}-n{kept.worlds}-v60" and rec["seed"] == kept.seed
    assert ck["cnn"] == kept.cnn and "overexpose" not in rec and rec.get("warm_share", 0.0) == kept.warm
    assert ("warmed or cooled" in ck["weights"]) == bool(kept.warm)
    net = train.Perception(ck["head_sizes"], kernel=train.CNN_KERNEL[ck["cnn"]])
    net.load_state_dict(ck["model"])
    sail = train.sail_tables(net, ck["image"]["mean"], ck["image"]["std"], tmp_path / "t.npz")
    assert sail == rec["sail_node_frame_recognition"]
    assert all(sail[m]["item_visible"]["accuracy"] >= 0.90 for m in data.MAPS)  # why each is a candidate
    now, kept_tables = np.load(tmp_path / "t.npz"), np.load(table_path)
    for m in data.MAPS:
        # to float rounding: another CPU's kernels (AVX-512 on an AMD EPYC) sum in another order, 2.3e-6 apart
        np.testing.assert_allclose(now[m], kept_tables[m], atol=1e-5)


def test_a_checkout_without_trained_backbones_reads_the_kept_copies(tmp_path, monkeypatch):
    """build/train/ first, export/backbones/ where build/train/ has none, and a named error where neither has it."""
    monkeypatch.setattr(train, "TRAIN_DIR", tmp_path)
    kept = data.ROOT / "export" / "backbones"
    assert train.kept_perception_files(train.Backbone("patch", 800)) == (kept / "perception-patch-n800.pt",
                                                                         kept / "perception-patch-n800-features.npz")
    f = train.load_features("grid", data.load_worlds(), "perception", train.Backbone("patch", 800))
    z = np.load(kept / "perception-patch-n800-features.npz")
    assert all(np.array_equal(f.table[m], z[m]) for m in data.MAPS)
    (tmp_path / "perception-patch-n800.pt").write_bytes(b"")  # one trained here wins
    assert train.kept_perception_files(train.Backbone("patch", 800))[0] == tmp_path / "perception-patch-n800.pt"
    with pytest.raises(SystemExit, match=r"perception-patch-n800-x30-features.npz is missing: run `python -m "
                       r"export.train perception --cnn patch --perception-worlds 800 --overexpose 0.3` first"):
        train.load_features("grid", data.load_worlds(), "perception", train.Backbone("patch", 800, 0.3))
    # the shipped models' backbone has a kept copy too, the same tables: a checkout trains on it without --restore
    restored = tmp_path / "restored"
    monkeypatch.setattr(train, "TRAIN_DIR", restored)
    restored.mkdir()
    train.restore_perception(data.ROOT / "models" / "vg-grid")
    made, = restored.glob("*-features.npz")
    z, k = np.load(made), np.load(kept / made.name)
    assert all(np.allclose(z[m], k[m], atol=1e-5) for m in data.MAPS)  # recomputed here: to float rounding


def test_a_run_on_the_warm_backbone_records_it_and_ships_it(tmp_path, monkeypatch):
    """The config names the backbone read (seed and warm views included), and the final checkpoint carries that
    backbone's weights and record, so an export of the run runs the backbone the navigator was trained on."""
    monkeypatch.setattr(train, "TRAIN_DIR", tmp_path)  # no build/train/ backbone: the kept copy is read
    warm = train.Backbone("patch", 800, warm=0.5, seed=1)
    model, vocab, worlds, feats, split, state, cfg, out = train.train_nav(
        "vg", "grid", epochs=1, batch=4, max_train=8, out_dir=tmp_path, quiet=True, features="perception",
        backbone=warm, name="warm")
    assert {k: cfg[k] for k in ("cnn", "perception_worlds", "warm", "perception_seed")} == warm.config()
    assert "overexpose" not in cfg and train.Backbone.of(cfg) == warm
    kept = torch.load(train.kept_perception_files(warm)[0], weights_only=False)
    train.finish("vg", "grid", model, vocab, worlds, feats, ([], split[1][:2], split[2][:2]), state, cfg, out)
    made = torch.load(out / "final.pt", weights_only=False)
    assert made["arch"] == "perception" and made["backbone_weights"] == kept["weights"]
    assert all(torch.equal(made["backbone"][k], kept["model"][k]) for k in kept["model"])
    assert made["training"]["backbone"]["seed"] == 1 and made["training"]["backbone"]["warm_share"] == 0.5


def test_camera_features_are_the_backbone_s_posteriors_of_random_camera_renders(episodes, tmp_path, monkeypatch):
    """--camera trains on the perception backbone's tables of the maps rendered through a random camera per frame:
    the same labels' evidence, blurred by the camera (not the clean tables, not equal to each other), cached, and
    refused without perception features."""
    monkeypatch.setattr(train, "TRAIN_DIR", tmp_path)
    train.restore_perception(data.ROOT / "models" / "vg-grid")
    worlds = data.load_worlds()
    clean = train.load_features("grid", worlds, "perception", SHIPPED)
    cams = train.camera_features(SHIPPED, cameras=2)
    assert len(cams) == 2 and cams[0].columns == clean.columns
    for m in data.MAPS:
        a, b, c = clean.table[m], cams[0].table[m], cams[1].table[m]
        assert a.shape == b.shape == c.shape
        assert not np.array_equal(a, b) and not np.array_equal(b, c)
        # a camera changes how sure the backbone is more often than what it sees: most posteriors move less than 0.5
        agree = np.mean(np.abs(a - b) < 0.5)
        assert agree > 0.8, f"{m}: the camera changed {1 - agree:.0%} of the posteriors by more than 0.5"
    again = train.camera_features(SHIPPED, cameras=2)
    assert all(np.array_equal(x.table[m], y.table[m]) for x, y in zip(cams, again) for m in data.MAPS)
    with pytest.raises(SystemExit, match="--camera .* needs --features perception"):
        train.train_nav("vg", "grid", epochs=1, max_train=8, out_dir=tmp_path, quiet=True, features="oracle", camera=0.5)
    monkeypatch.setattr(train, "CAMERAS", 2)  # the cached tables above
    *_, state, cfg, _ = train.train_nav("vg", "grid", epochs=1, batch=4, max_train=8, out_dir=tmp_path, quiet=True,
                                        features="perception", backbone=SHIPPED, camera=1.0, name="cam")
    assert state["epoch"] == 1 and cfg["camera"] == 1.0 and cfg["cameras"] == 2
    # --clean-teacher: in a camera batch a teacher that reads the student's features gets the clean table instead
    calls = []
    real_loss = train.nav_loss

    def spying_loss(model, vocab, worlds, seen, *a, teacher_feats=None, **k):
        calls.append((seen, teacher_feats))
        return real_loss(model, vocab, worlds, seen, *a, teacher_feats=teacher_feats, **k)

    def is_clean(f):
        return all(np.array_equal(f.table[m], clean.table[m]) for m in data.MAPS)

    monkeypatch.setattr(train, "nav_loss", spying_loss)
    monkeypatch.setattr(train, "load_teachers", lambda *a, **k: ([(_FeatureSpy(), None)], ["spy"]))
    with pytest.raises(SystemExit, match="--clean-teacher .* needs --camera and --distill-from"):
        train.train_nav("vg", "grid", epochs=1, max_train=8, out_dir=tmp_path, quiet=True, features="perception",
                        backbone=SHIPPED, camera=0.5, clean_teacher=True)
    *_, cfg, _ = train.train_nav("vg", "grid", epochs=1, batch=1, max_train=8, out_dir=tmp_path, quiet=True,
                                 features="perception", backbone=SHIPPED, camera=0.5, clean_teacher=True,
                                 distill_from=["spy"], name="cam-ct")
    assert cfg["clean_teacher"] is True and len(calls) == 8
    on_camera = [tf for seen, tf in calls if not is_clean(seen)]
    assert 0 < len(on_camera) < 8, "camera 0.5 over eight batches drew batches of one kind only"
    assert all(tf is not None and is_clean(tf) for tf in on_camera)
    assert all(tf is None for seen, tf in calls if is_clean(seen))


def test_an_oracle_run_keeps_a_final_checkpoint_to_teach_with_that_is_never_shipped(tmp_path, episodes, monkeypatch):
    """finish writes an oracle run's final.pt (arch oracle); oracle_final writes the same for a run finished before
    it did; an oracle student's teacher of it reads the student's labels; sweep ship refuses it."""
    from export import sweep
    worlds = data.load_worlds()
    train_eps, dev, test = data.splits(data.load_episodes(), "grid")
    vocab = data.Vocab.build(e["text"] for e in train_eps)
    feats = train.oracle_features(worlds)
    model = Navigator("vg", len(vocab), feats.table["grid"].shape[-1], heading=False)
    out = tmp_path / "oracle-grid-s1"
    out.mkdir()
    torch.save({"model": model.state_dict(), "epoch": 1}, out / "best.pt")
    cfg = dict(kind="vg", heldout="grid", seed=1, features="oracle", heading=False, late=False)
    state = {"best_epoch": 1, "epoch": 1, "wall": 0.0, "history": []}
    train.finish("vg", "grid", model, vocab, worlds, feats, ([], dev[:2], test[:2]), state, cfg, out)
    made = torch.load(out / "final.pt", weights_only=False)
    (out / "final.pt").unlink()
    again = torch.load(train.oracle_final(out), weights_only=False)
    assert made["arch"] == again["arch"] == "oracle" and made["vocab"] == again["vocab"] == vocab.words
    assert made["model"].keys() == again["model"].keys()
    assert all(torch.equal(made["model"][k], again["model"][k]) for k in made["model"])
    assert {k: v for k, v in made.items() if k != "model"} == {k: v for k, v in again.items() if k != "model"}
    (teacher, tf), = train.load_teachers(["oracle"], "grid", vocab, runs=tmp_path, worlds=worlds,
                                         student=("oracle", train.Backbone()))[0]
    assert tf is None and not teacher.use_heading
    monkeypatch.setattr(sweep, "RUNS", tmp_path)
    monkeypatch.setattr(sweep, "recorded", lambda: {("oracle", f, 1): {"dev_beam": 0.5, "seed": 1} for f in data.MAPS})
    with pytest.raises(SystemExit, match="oracle runs are never shipped"):
        sweep.ship("oracle", "vg", models=tmp_path / "models")
    # a configuration that reads the oracle is refused before any of its runs is looked for or trained again
    monkeypatch.setattr(sweep, "reproduce", lambda *a, **k: pytest.fail("trained an oracle run again to ship it"))
    with pytest.raises(SystemExit, match="oracle runs are never shipped"):
        sweep.ship("oracle-swap-md-nohead-kdvl2-ch", "vg", models=tmp_path / "models")
    from export.export import export_checkpoint
    with pytest.raises(SystemExit, match="an oracle run .* has no backbone to export"):
        export_checkpoint(out / "final.pt", tmp_path / "vg-grid")
    record = json.loads((out / "results.json").read_text())
    (out / "results.json").write_text(json.dumps(dict(record, config=dict(cfg, features="perception"))))
    with pytest.raises(SystemExit, match="not an oracle run"):
        train.oracle_final(out)


def test_a_wider_model_trains_resumes_teaches_and_exports_at_its_width(tmp_path, episodes):
    """--encoder-hidden 150: the encoder 150 each way, the decoder 300; the width survives resuming, final.pt,
    load_navigator (teachers) and the exporter, whose manifest and graphs carry it."""
    from export.export import export_checkpoint
    kw = dict(patience=5, batch=8, max_train=24, out_dir=tmp_path, quiet=True, enc_hidden=150, name="w")
    model, vocab, worlds, feats, (tr, dev, test), state, cfg, out = train.train_nav("lo", "jelly", epochs=1, **kw)
    assert model.encoder.hidden == 150 and model.decoder.hidden == 300 and cfg["enc_hidden"] == 150
    model, vocab, worlds, feats, (tr, dev, test), state, cfg, out = train.train_nav("lo", "jelly", epochs=2, **kw)
    assert state["epoch"] == 2  # resumed from last.pt at the same width
    train.finish("lo", "jelly", model, vocab, worlds, feats, (tr, dev[:2], test[:2]), state, cfg, out)
    ck = torch.load(out / "final.pt", weights_only=False)
    again = load_navigator(ck)
    assert again.decoder.hidden == 300
    assert all(torch.equal(again.state_dict()[k], v) for k, v in model.state_dict().items())
    diffs = export_checkpoint(out / "final.pt", tmp_path / "lo-jelly")
    assert all(d <= 1e-5 for g, d in diffs.items() if g != "encoder_synthetic_T64"), diffs
    man = json.loads((tmp_path / "lo-jelly" / "manifest.json").read_text())
    assert man["dims"]["encoder_hidden"] == 150 and man["dims"]["decoder_hidden"] == man["dims"]["states"] == 300
    assert man["graphs"]["decoder"]["inputs"]["h"]["shape"] == ["B", 300]
    # the paper's width records nothing, as every run before the option
    narrow = train.train_nav("lo", "jelly", epochs=1, **dict(kw, enc_hidden=100, name="n"))
    assert "enc_hidden" not in narrow[6] and narrow[0].decoder.hidden == 200


def test_chains_join_the_training_half_only_and_are_recorded(tmp_path, episodes):
    *_, (tr, dev, test), state, cfg, _ = train.train_nav("lo", "jelly", epochs=1, patience=5, batch=8,
                                                         max_train=40, out_dir=tmp_path, quiet=True, chains=True)
    plain, plain_dev, plain_test = data.splits(episodes, "jelly")
    joined = data.chains(plain[:40])
    assert joined and tr == plain[:40] + joined
    assert dev == plain_dev[:40] and test == plain_test
    assert cfg["chains"] is True and cfg["n_train"] == 40 + len(joined)


def test_detours_train_the_way_back_but_not_the_wrong_action(tmp_path, episodes):
    torch.manual_seed(0)
    worlds = data.load_worlds()
    feats = _random_features(worlds)
    eps = episodes["grid"][:16]
    vocab = data.Vocab.build(e["text"] for e in eps)
    model = Navigator("vg", len(vocab), 16).eval()
    # every sequence detoured: the loss is the plain loss of the detoured episodes, drawn from the same generator
    r = np.random.default_rng(7)
    detoured = [(data.detour(worlds[e["map"]], e, r) or e) if r.random() < 1.0 else e for e in eps]
    assert sum("wrong" in d for d in detoured) > 12
    got = train.nav_loss(model, vocab, worlds, feats, eps, rng=np.random.default_rng(7), detours=1.0)
    assert torch.equal(got, train.nav_loss(model, vocab, worlds, feats, detoured))
    assert not torch.equal(got, train.nav_loss(model, vocab, worlds, feats, eps))
    # the wrong action is the next step's previous action, never a target; the way back is taught
    d = next(d for d in detoured if "wrong" in d)
    _, _, pa, tgt = train.step_batch([d], worlds, feats, "vg")
    w = d["wrong"]
    assert tgt[0, w] == -100 and pa[0, w + 1, d["gold"][w]] == 1
    assert [int(x) for x in tgt[0, w + 1:len(d["gold"])]] == d["gold"][w + 1:]
    # recorded in the run's configuration
    *_, cfg, _ = train.train_nav("lo", "jelly", epochs=1, patience=5, batch=8, max_train=24, out_dir=tmp_path,
                                 quiet=True, detours=0.5)
    assert cfg["detours"] == 0.5


def test_ship_trains_a_recorded_run_again_and_refuses_one_that_does_not_repeat(tmp_path, monkeypatch):
    """A fresh checkout has runs.jsonl but not build/runs: `sweep ship` trains the best seed again, and ships it only
    if it repeats its record."""
    import sys
    from export import sweep
    monkeypatch.setattr(sweep, "RUNS", tmp_path)
    rec = {"config": "cfg", "heldout": "grid", "seed": 2, "dev_beam": 0.7414, "test_beam": 0.6636, "best_epoch": 10,
           "wall_time_seconds": 1.0}

    def training_that_gives(dev):  # stands in for export.train: writes what a finished run writes
        d = sweep.run_dir("cfg", "grid", 2)
        res = {"best_epoch": 10, "results": {"dev_beam": {"success": dev}, "test_beam": {"success": 0.66359}}}
        code = (f"import json, pathlib; d = pathlib.Path({str(d)!r}); (d / 'results.json').write_text(json.dumps({res!r})); "
                "(d / 'final.pt').write_bytes(b'ck')")
        return lambda *job: [sys.executable, "-c", code]

    monkeypatch.setattr(sweep, "command", training_that_gives(0.74142))
    assert sweep.reproduce([rec]) == [tmp_path / "cfg-grid-s2" / "final.pt"]
    (tmp_path / "cfg-grid-s2" / "final.pt").unlink()
    monkeypatch.setattr(sweep, "command", training_that_gives(0.7437))
    with pytest.raises(SystemExit, match=r"does not reproduce its record .*dev_beam.*0\.7414, 0\.7437"):
        sweep.reproduce([rec])
    monkeypatch.setattr(sweep, "command", lambda *job: [sys.executable, "-c", "raise SystemExit(3)"])
    with pytest.raises(SystemExit, match=r"failed \(exit 3\): see .*stdout\.log"):
        sweep.reproduce([rec])


def test_reproduce_trains_two_at_a_time_and_returns_every_checkpoint_in_order(tmp_path, monkeypatch):
    """Shipping three folds on a fresh checkout trains the missing best seeds side by side, not one after another."""
    import sys
    from export import sweep
    monkeypatch.setattr(sweep, "RUNS", tmp_path)
    recs = [{"config": "cfg", "heldout": f, "seed": 1, "dev_beam": 0.7, "test_beam": 0.6, "best_epoch": 3,
             "wall_time_seconds": 1.0} for f in ("grid", "jelly", "l")]
    marks = tmp_path / "marks"
    marks.mkdir()

    wait = 30  # seconds a training waits for a second one to start before it fails

    def training(config, fold, seed):  # writes its record, once a second training has started
        d = sweep.run_dir(config, fold, seed)
        res = {"best_epoch": 3, "results": {"dev_beam": {"success": 0.7}, "test_beam": {"success": 0.6}}}
        code = (f"import json, pathlib, time; m = pathlib.Path({str(marks)!r}); (m / {fold!r}).touch(); "
                f"t = time.time()\nwhile len(list(m.iterdir())) < 2 and time.time() - t < {wait}: time.sleep(0.05)\n"
                f"assert len(list(m.iterdir())) >= 2, 'trained alone'\n"
                f"d = pathlib.Path({str(d)!r}); (d / 'results.json').write_text(json.dumps({res!r})); "
                "(d / 'final.pt').write_bytes(b'ck')")
        return [sys.executable, "-c", code]

    monkeypatch.setattr(sweep, "command", training)
    assert sweep.reproduce(recs, parallel=2) == [tmp_path / f"cfg-{f}-s1" / "final.pt" for f in ("grid", "jelly", "l")]
    for f in ("grid", "jelly", "l"):
        (marks / f).unlink()
    wait = 1
    with pytest.raises(SystemExit, match=r"cfg-grid-s1 again failed"):  # one at a time, the first trains alone
        sweep.reproduce(recs, parallel=1)


def test_ship_within_takes_the_best_dev_seed_of_those_that_keep_within_the_bound_under_every_camera_change(
        tmp_path, monkeypatch):
    """`sweep ship C --seeds ... --within 1`: per fold the best-on-dev seed among the named seeds whose dev success
    falls by at most a point under each change; a fold with none ships nothing anywhere."""
    from export import export as exporter, sweep
    dev = {("grid", 6): 0.74, ("grid", 7): 0.76, ("grid", 8): 0.73, ("jelly", 6): 0.78, ("jelly", 7): 0.78,
           ("jelly", 8): 0.77, ("l", 6): 0.73, ("l", 7): 0.72, ("l", 8): 0.75, ("grid", 1): 0.99, ("jelly", 1): 0.99,
           ("l", 1): 0.99}
    recs = {("cfg", f, s): {"config": "cfg", "heldout": f, "seed": s, "dev_beam": v} for (f, s), v in dev.items()}
    calm = {"dark": 0.2, "bright": -0.5, "tint": 0.9, "blur": 0.0, "noise": 1.0}
    drops = {k: dict(calm) for k in dev}
    drops[("grid", 7)]["tint"] = 1.24  # grid's best on dev is not robust: seed 6 instead
    drops[("l", 8)]["bright"] = 1.87  # so is l's: seed 6
    monkeypatch.setattr(sweep, "RUNS", tmp_path / "runs")
    monkeypatch.setattr(sweep, "recorded", lambda: recs)
    measured = []
    monkeypatch.setattr(sweep, "dev_drops", lambda config, runs, parallel=2: measured.append(
        {f: sorted(r["seed"] for r in rs) for f, rs in runs.items()}) or drops)
    exported = {}
    monkeypatch.setattr(exporter, "export_checkpoint", lambda ck, out: exported.setdefault(
        out.name, torch.load(ck, weights_only=False)) and {})
    for f, s in dev:
        d = sweep.run_dir("cfg", f, s)
        d.mkdir(parents=True)
        torch.save({"name": "x", "training": {"name": "x", "selection": "best dev"}, "seed": s}, d / "final.pt")
    sweep.ship("cfg", "vg", models=tmp_path / "models", seeds=[6, 7, 8], within=1.0)
    assert measured == [{f: [6, 7, 8] for f in data.MAPS}]  # seed 1, best on dev everywhere, is not among them
    assert {n: c["seed"] for n, c in exported.items()} == {"vg-grid": 6, "vg-jelly": 6, "vg-l": 6}  # jelly: a tie
    assert exported["vg-l"]["training"]["selection"] == (
        "best dev; seed 6 of seeds [6, 7, 8] by dev beam success among those within 1.0 points of dev under every "
        "camera change (configuration cfg, export/sweep.py)")
    assert exported["vg-l"]["name"] == exported["vg-l"]["training"]["name"] == "vg-l"
    # without the bound: the best on dev of the named seeds
    exported.clear()
    sweep.ship("cfg", "vg", models=tmp_path / "models", seeds=[6, 7, 8])
    assert {n: c["seed"] for n, c in exported.items()} == {"vg-grid": 7, "vg-jelly": 6, "vg-l": 8}
    assert len(measured) == 1  # and no robustness run
    # a fold where every seed loses more than the bound: an error naming it, and nothing exported on any fold
    exported.clear()
    for s in (6, 7, 8):
        drops[("jelly", s)]["dark"] = 1.5
    with pytest.raises(SystemExit, match=r"jelly: no seed keeps within 1\.0 points .*seed 6 dark -1\.50.*nothing shipped"):
        sweep.ship("cfg", "vg", models=tmp_path / "models", seeds=[6, 7, 8], within=1.0)
    assert exported == {}
    with pytest.raises(SystemExit, match=r"no recorded run of cfg on grid among seeds \[9\]"):
        sweep.ship("cfg", "vg", models=tmp_path / "models", seeds=[9])
    with pytest.raises(SystemExit, match=r"--within: lo-ch is language only"):
        sweep.ship("lo-ch", "lo", models=tmp_path / "models", within=1.0)
