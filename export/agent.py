"""The reference agent: a trained model deciding actions with the spec beam (export/beam.py), over backbone
features looked up per (map, node, direction). What fixtures, crosscheck and evaluation in training share."""
import numpy as np
import torch

from . import data
from .beam import beam_search
from .data import MAX_TOKENS


class Features:
    """Backbone features per (map, node, absolute direction): table[map] [n_nodes, 4, F] (dir order 0,90,180,270)."""

    def __init__(self, table, worlds, columns=None):
        self.table, self.worlds, self.columns = table, worlds, columns

    def obs(self, m, pose):
        x, y, h = pose
        i = self.worlds[m].node_index[(x, y)]
        return np.concatenate([self.table[m][i, d // 90] for d in data.view_directions(h)])


def one_hot(i, n=4):
    v = np.zeros(n, dtype=np.float32)
    if i is not None:
        v[i] = 1.0
    return v


def pad_tokens(ids, T=MAX_TOKENS):
    t = np.zeros((1, T), dtype=np.int64)
    t[0, :len(ids)] = ids
    return t


class Agent:
    """A trained model + world + observations, exposing the beam's scorer (inference, B = live hypotheses)."""

    def __init__(self, model, vocab, worlds, feats=None):
        self.model, self.vocab, self.worlds, self.feats = model.eval(), vocab, worlds, feats

    @torch.no_grad()
    def encode(self, text):
        tok = torch.from_numpy(pad_tokens(self.vocab.encode(text)))
        mask = (tok != 0).float()
        states, h0, c0 = self.model.encoder(tok, mask)
        return states, mask, h0[0], c0[0]

    @torch.no_grad()
    def decode(self, m, states, mask, poses, prevs, hs, cs):
        pa = torch.from_numpy(np.stack([one_hot(p) for p in prevs]))
        if self.model.kind == "vg":
            u = torch.from_numpy(np.stack([self.feats.obs(m, p) for p in poses]))
            hd = torch.from_numpy(np.stack([one_hot(p[2] // 90) for p in poses]))
            x = self.model.decoder_input(u, hd, pa)
        else:
            x = pa
        lp, h, c, _ = self.model.decoder(states, mask, x, torch.stack(hs), torch.stack(cs))
        return lp.numpy(), list(h), list(c)

    def run(self, ep, K):
        m, w = ep["map"], self.worlds[ep["map"]]
        states, mask, h0, c0 = self.encode(ep["text"])
        score = lambda poses, prevs, hs, cs: self.decode(m, states, mask, poses, prevs, hs, cs)
        hy = beam_search(score, w.can_move, w.step, ep["start_pose"], h0, c0, K=K)
        return hy

    def teacher(self, ep):
        m, w = ep["map"], self.worlds[ep["map"]]
        states, mask, h, c = self.encode(ep["text"])
        out, prev = [], None
        for pose, a in zip(data.gold_poses(w, ep), ep["gold"]):
            lp, hs, cs = self.decode(m, states, mask, [pose], [prev], [h], [c])
            h, c, prev = hs[0], cs[0], a
            out.append(lp[0])
        return out


class Ensemble:
    """Several agents deciding as one: at every step the mean of their action probabilities, each agent keeping
    its own recurrent state. The teachers of ensemble distillation (train.py --distill-from), measured."""

    def __init__(self, agents):
        self.agents = agents

    def run(self, ep, K):
        m, w = ep["map"], self.agents[0].worlds[ep["map"]]
        enc = [a.encode(ep["text"]) for a in self.agents]

        def score(poses, prevs, hs, cs):
            lps, H, C = [], [], []
            for i, (a, (states, mask, _, _)) in enumerate(zip(self.agents, enc)):
                lp, h, c = a.decode(m, states, mask, poses, prevs, [x[i] for x in hs], [x[i] for x in cs])
                lps.append(lp); H.append(h); C.append(c)
            lp = np.log(np.exp(np.stack(lps)).mean(0)).astype(np.float32)
            return lp, list(zip(*H)), list(zip(*C))  # per hypothesis, a tuple of the agents' states

        h0, c0 = tuple(e[2] for e in enc), tuple(e[3] for e in enc)
        return beam_search(score, w.can_move, w.step, ep["start_pose"], h0, c0, K=K)


def evaluate(agent, eps, K):
    ok = pos = 0
    for ep in eps:
        hy = agent.run(ep, K)
        ok += data.success(hy.pose, ep["goal_pose"])
        pos += data.position_success(hy.pose, ep["goal_pose"])
    return {"success": ok / len(eps), "position_success": pos / len(eps), "n": len(eps)}


def normalise(imgs, mean, std):
    x = imgs.astype(np.float32) * np.float32(1.0 / 255.0)
    x = (x - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))
