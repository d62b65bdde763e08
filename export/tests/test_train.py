import numpy as np
import torch

from export import data, train
from export.model import Navigator


def test_two_epoch_smoke_training_lowers_loss(tmp_path, episodes):
    _, _, _, _, _, state, _, _ = train.train_nav("lo", "jelly", epochs=2, patience=5, batch=8, max_train=24,
                                                 out_dir=tmp_path, quiet=True)
    h = state["history"]
    assert len(h) == 2 and h[1]["loss"] < h[0]["loss"]


def test_vg_smoke_steps_lower_loss(episodes):
    torch.manual_seed(0)
    worlds = data.load_worlds()
    rng = np.random.default_rng(0)
    feats = train.Features({m: rng.standard_normal((len(worlds[m].nodes), 4, 16)).astype(np.float32)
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
