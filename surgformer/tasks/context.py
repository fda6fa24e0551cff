"""The gesture context a whole-trial gesture predictor reads beside the kinematics: what makes durations
learnable, from the labels up to each frame only, offline (a batch of rows) and one frame at a time (streaming)."""

from __future__ import annotations

import torch


def segment_starts(g: torch.Tensor) -> torch.Tensor:
    """[...,T] labels -> [...,T] the frame each frame's segment began at in its row: each segment's first frame
    scattered to its number (the running count of changes) and read back by it, exact at any length, a handful of
    graph operations (ONNX has no cummax)."""
    rows = g.reshape(-1, g.shape[-1])
    B, T = rows.shape
    change = torch.ones_like(rows, dtype=torch.bool)
    change[:, 1:] = rows[:, 1:] != rows[:, :-1]
    t = torch.arange(T, device=g.device).expand(B, T)
    k = change.long().cumsum(1)  # [B,T] the segment's number, from 1
    first = torch.zeros(B, T + 1, dtype=t.dtype, device=g.device)  # (0: where every other frame writes 0)
    first = first.scatter(1, torch.where(change, k, 0), torch.where(change, t, 0))
    return first.gather(1, k).reshape(g.shape)


def gesture_context(g: torch.Tensor, start: torch.Tensor, hz: int, n_classes: int) -> torch.Tensor:
    """What makes durations learnable, from the labels up to each frame only: [B,T] -> [B,T,2C+2] = onehot of
    the current gesture, onehot of the gesture before it (zeros before the second segment), seconds the current
    gesture has lasted / 10, seconds since the trial started / 100. `start`: each row's first frame in its trial."""
    B, T = g.shape
    t = torch.arange(T, device=g.device).expand(B, T)
    seg_start = segment_starts(g)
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
