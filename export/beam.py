"""Beam search exactly as the shared spec (interfaces: "Beam search"), ending as soon as the answer is settled
(`settled`, the same answer in fewer rounds); K = 1 is greedy.

The scorer is any callable score(poses, prev_actions, h, c) -> (log_probs [n,4], h_out [n,...], c_out [n,...])
(numpy float32 log-probs); `can_move(pose)` gives MOVE legality. Scores are summed in float32 in path order
(score = f32(score + f32(log_prob))), as the Rust runtime does.
"""
import numpy as np

from .data import MAX_STEPS, MOVE, STOP


class Hyp:
    __slots__ = ("pose", "h", "c", "prev", "score", "actions", "finished")

    def __init__(self, pose, h, c, prev, score, actions, finished):
        self.pose, self.h, self.c, self.prev = pose, h, c, prev
        self.score, self.actions, self.finished = score, actions, finished


def settled(beam):
    """The answer can no longer change: the best hypothesis (the beam is sorted) has finished and scores strictly
    above every unfinished one. Scores only fall as actions are added (log-softmax ≤ 0), so no unfinished one can end
    at or above it and it keeps its place: running on until the K best have all finished gives the same answer."""
    open_ = next((hy for hy in beam if not hy.finished), None)
    return open_ is not None and beam[0].finished and beam[0].score > open_.score


def beam_search(score, can_move, step, start, h0, c0, K=10, max_steps=MAX_STEPS, prev=None):
    """step(pose, action) -> next pose. Returns the answer Hyp (actions, score (np.float32), pose).
    prev: the action the robot took last (None at an instruction's start; the receding-horizon beam's later
    searches start from a robot that has moved)."""
    beam = [Hyp(start, h0, c0, prev, np.float32(0.0), [], False)]
    for _ in range(max_steps):
        live = [hy for hy in beam if not hy.finished]
        if not live:
            break
        lp, hs, cs = score([hy.pose for hy in live], [hy.prev for hy in live],
                           [hy.h for hy in live], [hy.c for hy in live])
        cands, j = [], 0
        for hy in beam:
            if hy.finished:
                cands.append(hy)
                continue
            for a in range(4):
                if a == MOVE and not can_move(hy.pose):
                    continue
                s = np.float32(hy.score + np.float32(lp[j][a]))
                pose = hy.pose if a == STOP else step(hy.pose, a)
                cands.append(Hyp(pose, hs[j], cs[j], a, s, hy.actions + [a], a == STOP))
            j += 1
        cands.sort(key=lambda hy: -float(hy.score))  # stable: ties keep hypothesis then action order
        beam = cands[:K]
        if all(hy.finished for hy in beam) or settled(beam):
            break
    for hy in beam:
        if hy.finished:
            return hy
    return beam[0]
