"""Gesture prediction: the next T_pred samples of gestures, from the kinematics and the current gestures.

The task's own: the gesture context a whole-trial model reads, the duration-aware output, the hold prior, the
switch margin, the grammar and its baselines. How each regime reads, decodes and streams lives in
surgformer/regimes/window.py and trial.py."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from surgformer import segmental
from surgformer.errors import ConfigError
from surgformer.tasks.gestures import GestureTask

HEADS = ("auto", "classifier", "duration")  # auto: the regime's (duration for whole-trial models)


def gesture_context(g: torch.Tensor, start: torch.Tensor, hz: int, n_classes: int) -> torch.Tensor:
    """What makes durations learnable, from the labels up to each frame only: [B,T] -> [B,T,2C+2] = onehot of
    the current gesture, onehot of the gesture before it (zeros before the second segment), seconds the current
    gesture has lasted / 10, seconds since the trial started / 100. `start`: each row's first frame in its trial."""
    B, T = g.shape
    t = torch.arange(T, device=g.device).expand(B, T)
    change = torch.ones_like(g, dtype=torch.bool)
    change[:, 1:] = g[:, 1:] != g[:, :-1]
    seg_start = torch.where(change, t, torch.zeros_like(t)).cummax(1).values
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


def futures(x: torch.Tensor, steps: int) -> torch.Tensor:
    """[B,T,...] -> [B,T,steps,...]: row t holds x[t+1..t+steps] (zeros past the end)."""
    pad = torch.zeros_like(x[:, :steps])
    x = torch.cat([x, pad], 1)
    return torch.stack([x[:, j + 1: j + 1 + x.shape[1] - steps] for j in range(steps)], 2)


def mixture_logprobs(out: torch.Tensor, current: torch.Tensor, steps: int) -> torch.Tensor:
    """The duration-aware head: out [...,steps + C] = per-step logits that the current gesture ends at that step
    (a hazard) and the logits of the gesture that comes next. log P(g_{t+j} = c) for c = current is log S_j (the
    chance it has not ended by step j); for any other c it is log(1 - S_j) + log q(c). -> [..., steps, C]."""
    hazard, nxt = out[..., :steps], out[..., steps:]
    log_survive = F.logsigmoid(-hazard).cumsum(-1)  # [..., steps]
    log_ended = torch.log((-torch.expm1(log_survive)).clamp(min=1e-12))
    cur = F.one_hot(current, nxt.shape[-1]).bool()
    log_q = nxt.masked_fill(cur, float("-inf")).log_softmax(-1)  # the next gesture differs from the current
    mix = log_ended[..., None] + log_q[..., None, :]
    return torch.where(cur[..., None, :], log_survive[..., None].expand_as(mix), mix)


class GesturePrediction(GestureTask):
    """K[t+1..t+T_obs] and the current gestures -> the gestures of the next T_pred samples. The current gestures
    are ground truth here (the paper's row); the cascade feeds the recogniser's estimates. `head`: classifier
    (each future step's gesture; the paper's) or duration (per future step the chance the current gesture has
    ended, and which gesture comes next; whole-trial models); `hold_prior`: start from "the current gesture
    goes on"; `switch_margin`: predict a change only where the model is that much surer of it (test time)."""

    NAME = "gesture_pred"
    STREAM_INPUTS = ("gesture",)

    def __init__(self, hold_prior: bool = False, head: str = "classifier", switch_margin: float = 0.0, **kw):
        if head not in HEADS:
            raise ConfigError(f"task.options.head must be one of {HEADS}, got {head!r}")
        if not 0.0 <= switch_margin < 1.0:
            raise ConfigError(f"task.options.switch_margin must be in [0, 1), got {switch_margin}")
        self.head, self.switch_margin = head, float(switch_margin)
        super().__init__(hold_prior=hold_prior, head=head, switch_margin=switch_margin, **kw)
        self.hparams["head"] = head  # what was built (a regime resolves "auto"), not what was asked
        # not in the paper: a learned bonus on the last observed gesture's logit, so the model starts from
        # "the current gesture goes on" (a strong baseline 1 s ahead) and learns when it ends
        self.hold = nn.Parameter(torch.tensor(4.0)) if hold_prior else None

    def headline(self):
        return ["test/acc", "baseline/previous_gesture/acc", "baseline/grammar/acc", "baseline/majority/acc",
                *self.segmental_headline()]

    def timeline_title(self) -> str:
        return (f"prediction {self.spec.pred / self.hz:g} s ahead, online (latest forecast of each frame) and "
                "offline (forecasts averaged)")

    def describe(self, out: dict) -> str:
        return "next: " + " ".join(f"G{g}" for g in out["future_gestures"])

    # -- baselines
    def grammar(self, dm) -> tuple[np.ndarray, np.ndarray]:
        """From the training trials' transcriptions: the most frequent gesture after each one, and each
        gesture's mean duration in samples (a gesture never seen gets itself and an infinite duration)."""
        C = self.n_classes
        follow, total, count = np.zeros((C, C)), np.zeros(C), np.zeros(C)
        covered = dm.split_frames("train")  # cv=holdout has no training trials: the trials its windows touch
        train = dm.trial_split.train if dm.trial_split is not None else np.unique(dm.seqs.trial_of(np.flatnonzero(
            covered)))
        for i in train:
            segs = segmental.segments(dm.seqs.labels[dm.seqs.offsets[i]: dm.seqs.offsets[i + 1]])
            for (a, s, e), nxt in zip(segs, [*segs[1:], None]):
                total[a] += e - s
                count[a] += 1
                if nxt is not None:
                    follow[a, nxt[0]] += 1
        nxt = np.where(follow.sum(1) > 0, follow.argmax(1), np.arange(C))
        return nxt, np.where(count > 0, total / np.maximum(count, 1), np.inf)

    def baselines(self, dm):
        """On the test windows: majority class; the current gesture held (previous_gesture); the transcription
        grammar: the current gesture until its mean duration on the training users has passed, then the most
        frequent gesture after it."""
        labels = dm.seqs.labels
        s, starts = dm.spec, dm.split.test
        obs = starts[:, None] + s.past + np.arange(s.obs)
        fut = starts[:, None] + s.past + s.obs + np.arange(s.pred)
        target, last = labels[fut], labels[obs[:, -1]][:, None]
        nxt, mean_dur = self.grammar(dm)
        since = elapsed(labels, dm.seqs.offsets)[obs[:, -1]][:, None]  # samples the current gesture has lasted
        # frame t+j would be the gesture's (since + 1 + j)-th sample
        grammar = np.where(since + 1 + np.arange(1, s.pred + 1) > mean_dur[last], nxt[last], last)
        return {"baseline/majority/acc": float((target == self.majority(dm)).mean()),
                "baseline/previous_gesture/acc": float((last == target).mean()),
                "baseline/grammar/acc": float((grammar == target).mean())}


def pad(rows: list[np.ndarray], value: int) -> torch.Tensor:
    """Label arrays of different lengths -> [B, longest] int64, padded with `value`."""
    out = torch.full((len(rows), max(len(r) for r in rows)), value, dtype=torch.long)
    for j, r in enumerate(rows):
        out[j, : len(r)] = torch.from_numpy(np.asarray(r, dtype=np.int64))
    return out


def elapsed(labels: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """For every frame, how many samples earlier its gesture began (0 on a segment's first frame), within its
    trial: uses no later frame."""
    idx = np.arange(len(labels))
    start = np.zeros(len(labels), dtype=bool)
    start[offsets[:-1][offsets[:-1] < len(labels)]] = True
    start[1:] |= labels[1:] != labels[:-1]
    return idx - np.maximum.accumulate(np.where(start, idx, 0))
