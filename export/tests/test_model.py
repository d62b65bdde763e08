import math

import torch

from export.model import Decoder, Encoder, Navigator


def test_shapes():
    torch.manual_seed(0)
    for kind, fd in (("vg", 128), ("lo", 0)):
        m = Navigator(kind, 50, fd).eval()
        tok = torch.tensor([[5, 6, 7, 0, 0], [8, 9, 0, 0, 0]])
        mask = (tok != 0).float()
        states, h0, c0 = m.encoder(tok, mask)
        assert states.shape == (2, 5, 200) and h0.shape == (2, 200) and c0.shape == (2, 200)
        assert torch.all(states[0, 3:] == 0) and torch.all(states[1, 2:] == 0)
        L = 3
        u = torch.randn(2, L, 4 * fd) if kind == "vg" else None
        lp = m.teacher_forcing(tok, mask, u, torch.zeros(2, L, 4), torch.zeros(2, L, 4))
        assert lp.shape == (2, L, 4)
        assert torch.allclose(lp.exp().sum(-1), torch.ones(2, L), atol=1e-5)
        if kind == "vg":
            assert m.head(torch.randn(7, 4 * fd)).shape == (7, 100)


def test_encoder_padding_exact():
    torch.manual_seed(1)
    enc = Encoder(30).eval()
    tok = torch.tensor([[3, 4, 5]])
    s1, h1, c1 = enc(tok, torch.ones(1, 3))
    tp = torch.tensor([[3, 4, 5] + [0] * 61])
    s2, h2, c2 = enc(tp, (tp != 0).float())
    assert torch.allclose(s1, s2[:, :3], atol=1e-7) and torch.all(s2[:, 3:] == 0)
    assert torch.allclose(h1, h2, atol=1e-7) and torch.allclose(c1, c2, atol=1e-7)
    # backward direction starts at the last real token: its state at position 2 saw only token 5
    s3, _, _ = enc(torch.tensor([[5]]), torch.ones(1, 1))
    assert torch.allclose(s1[0, 2, 100:], s3[0, 0, 100:], atol=1e-7)


def test_attention_scaling_hand_checked():
    """Zero weights: gates = biases, so h_t is known in closed form; 2 words with chosen states."""
    dec = Decoder(4).eval()
    with torch.no_grad():
        for p in dec.parameters():
            p.zero_()
        H = 200
        b = dec.ih.bias
        b[0:H] = 10.0          # input gate ~ 1
        b[2 * H:3 * H] = 0.5   # g = tanh(0.5)
        b[3 * H:] = 10.0       # output gate ~ 1
        dec.w_c.weight[:, :200] = torch.eye(200)  # ĥ = tanh(ctx)
    sig = lambda x: 1 / (1 + math.exp(-x))
    c_t = sig(10.0) * math.tanh(0.5)
    h_t = sig(10.0) * math.tanh(c_t)
    s1, s2 = torch.zeros(200), torch.zeros(200)
    s1[:50] = 1.0       # dot(h_t, s1) = 50 h_t
    s2[:10] = 2.0
    s2[100] = 3.0       # h_t is the same on every dim: dot(h_t, s2) = (20 + 3) h_t
    N = 2
    e1, e2 = 50 * h_t / math.sqrt(N), 23 * h_t / math.sqrt(N)
    a1 = math.exp(e1) / (math.exp(e1) + math.exp(e2))
    a2 = 1 - a1
    for T in (2, 7):  # padding T > N must not change anything
        states = torch.zeros(1, T, 200)
        states[0, 0], states[0, 1] = s1, s2
        mask = torch.zeros(1, T)
        mask[0, :2] = 1
        lp, h_out, c_out, att = dec(states, mask, torch.zeros(1, 4), torch.zeros(1, 200), torch.zeros(1, 200))
        assert abs(att[0, 0].item() - a1) < 1e-6 and abs(att[0, 1].item() - a2) < 1e-6
        assert torch.all(att[0, 2:] == 0)
        ctx = a1 * s1 + a2 * s2
        assert torch.allclose(h_out[0], torch.tanh(ctx), atol=1e-6)
        assert torch.allclose(c_out[0], torch.full((200,), c_t), atol=1e-6)
        assert torch.allclose(lp, torch.full((1, 4), math.log(0.25)), atol=1e-6)  # W_o = 0
        # the log-odds of the two weights are (50 - 23) h_t / sqrt(N), not (50 - 23) h_t: scaling applied
        log_odds = math.log(att[0, 0].item() / att[0, 1].item())
        assert abs(log_odds - 27 * h_t / math.sqrt(2)) < 1e-3 and abs(log_odds - 27 * h_t) > 1.0
