"""The gesture context a whole-trial gesture predictor reads beside the kinematics: what makes durations
learnable, from the labels up to each frame only, offline (a batch of rows) and one frame at a time (streaming)."""

from __future__ import annotations

import torch


def segment_starts(change: torch.Tensor) -> torch.Tensor:
    """[B,T] booleans, True where a segment begins (always at t = 0) -> [B,T] the frame its segment began at: each
    segment's first frame scattered to its number (the running count of starts) and read back by it; a handful
    of graph operations where a running maximum (ONNX has no cummax) took a hundred."""
    B, T = change.shape
    t = torch.arange(T, device=change.device).expand(B, T)
    k = change.long().cumsum(1)  # [B,T] the segment's number, from 1
    first = torch.zeros(B, T + 1, dtype=t.dtype, device=change.device)  # (0: where every other frame writes 0)
    first = first.scatter(1, torch.where(change, k, 0), torch.where(change, t, 0))
    return first.gather(1, k)


def gesture_context(g: torch.Tensor, start: torch.Tensor, hz: int, n_classes: int) -> torch.Tensor:
    """What makes durations learnable, from the labels up to each frame only: [B,T] -> [B,T,2C+2] = onehot of
    the current gesture, onehot of the gesture before it (zeros before the second segment), seconds the current
    gesture has lasted / 10, seconds since the trial started / 100. `start`: each row's first frame in its trial."""
    B, T = g.shape
    t = torch.arange(T, device=g.device).expand(B, T)
    change = torch.ones_like(g, dtype=torch.bool)
    change[:, 1:] = g[:, 1:] != g[:, :-1]
    seg_start = segment_starts(change)
    has_prev = seg_start > 0
    prev = g.gather(1, (seg_start - 1).clamp(min=0))
    eye = torch.eye(n_classes, device=g.device)
    return torch.cat([eye[g], eye[prev] * has_prev[..., None], ((t - seg_start)[..., None] / (10.0 * hz)),
                      ((t + start[:, None])[..., None] / (100.0 * hz))], -1)


class ContextState:
    """gesture_context one frame at a time (streaming): equal to the offline features of the same labels."""

    def __init__(self, hz: int, n_classes: int):
        self.hz, self.eye, self.t, self.cur, self.prev, self.since = hz, torch.eye(n_classes), 0, None, None, 0

    def step(self, g: int) -> torch.Tensor:
        if self.cur is None or g != self.cur:
            self.prev, self.cur, self.since = self.cur, g, self.t
        prev = self.eye[self.prev] if self.prev is not None else torch.zeros(len(self.eye))
        x = torch.cat([self.eye[g], prev, torch.tensor([(self.t - self.since) / (10.0 * self.hz),
                                                        self.t / (100.0 * self.hz)])])
        self.t += 1
        return x
