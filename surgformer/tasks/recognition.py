"""Gesture recognition: the current gesture of every frame, from the kinematics.

The task's own: its options, the training users' gesture transitions (for the HMM filter), the HMM filter
itself, the headline and test-time options. How a window model decodes (the paper's autoregressive decoder,
beam search, the parallel decoder) and how a whole-trial model is trained and scored at 30 Hz live in
surgformer/regimes/window/recognition.py and trial/recognition.py."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from surgformer.data.windows import WindowSpec, samples
from surgformer.errors import ConfigError
from surgformer.tasks.base import TaskModule
from surgformer.tasks.gestures import GestureTask
from surgformer.tasks.options import Options, option

FILTERS = ("none", "hmm")
STARTS = ("random", "zeros", "learned")
UNSEEN = -30.0  # log-prior below which a gesture counts as never seen in training


@dataclass(frozen=True)
class RecognitionOptions(Options):
    TASK = "gesture_recog"

    decoder: str = option("parallel", "window Transformer: parallel (no label input, one pass) | autoregressive "
                          "(the paper's, fed its own labels)", choices=("parallel", "autoregressive"))
    start: str = option("zeros", "autoregressive decoder, first input at test: zeros | random (the paper's R, "
                        "drawn anew per window) | learned", choices=STARTS, test_time=True)
    scheduled_sampling: float = option(0.0, "autoregressive decoder: the largest chance that a training input is "
                                       "the model's own label (0: teacher forcing)", lo=0.0, hi=1.0)
    beam: int = option(4, "autoregressive decoder: beam width at test (1: greedy)", lo=1, test_time=True)
    smoothing: float = option(0.15, "whole-trial models: weight of MS-TCN's truncated smoothing loss (0: "
                              "cross-entropy only)", lo=0.0)
    filter: str = option("none", "whole-trial models: none | hmm (the training users' gesture transitions as an "
                         "HMM over the frame posteriors: forward filtering online, Viterbi offline)",
                         choices=FILTERS, test_time=True)
    filter_weight: float = option(0.5, "filter=hmm: weight of the transitions (0: no memory, only unseen gestures "
                                  "removed)", lo=0.0, test_time=True)


class GestureRecognition(GestureTask):
    """K[t+1..t+T] -> G[t+1..t+T]; its options are RecognitionOptions (window models: `decoder`, `start`,
    `scheduled_sampling`, `beam`; whole-trial models: `smoothing`, `filter`, `filter_weight`). An option of the
    other regime at its default is not used; set otherwise, it is a config error."""

    NAME = "gesture_recog"
    OPTIONS = RecognitionOptions
    ONLINE_ONLY = False
    PAST = 1
    REFIT_STATE = TaskModule.REFIT_STATE + ("log_trans", "log_prior")

    def init_task(self):
        super().init_task()
        # the training users' gesture transitions at the model's rate (log), for filter=hmm
        self.register_buffer("log_trans", torch.zeros(self.n_classes, self.n_classes))
        self.register_buffer("log_prior", torch.zeros(self.n_classes))

    autoregressive = False  # the window regime's Transformer decoder fed its own labels

    @classmethod
    def window(cls, hz, t_obs, t_pred):
        return WindowSpec(cls.PAST, samples(t_obs, hz), 0)

    def check_test_option(self, key: str, value) -> None:
        if key == "start" and value not in ("random", "zeros"):
            raise ConfigError("start=learned needs training (the start vector is a trained parameter)")
        if key == "beam" and (value < 1 or not self.autoregressive):
            raise ConfigError("beam needs an autoregressive Transformer and a width >= 1")

    def headline(self):
        tf = ["test/acc_teacher_forced"] if self.autoregressive else []
        return ["test/acc", *tf, "baseline/majority/acc", *self.segmental_headline()]

    def fit_to(self, dm):
        super().fit_to(dm)
        if dm.trial_split is None:  # cv=holdout: windows, not trials
            return
        C, counts = self.n_classes, np.ones((self.n_classes, self.n_classes))  # add-one: no transition impossible
        prior = np.zeros(C)
        for i in dm.trial_split.train:
            y = dm.seqs.labels[dm.seqs.rows(i)]
            np.add.at(counts, (y[:-1], y[1:]), 1)
            prior += np.bincount(y, minlength=C)
        self.log_trans.copy_(torch.from_numpy(np.log(counts / counts.sum(1, keepdims=True))))
        with np.errstate(divide="ignore"):  # log 0: a gesture no training user performed
            self.log_prior.copy_(torch.from_numpy(np.log(prior / prior.sum())))

    def hmm(self, logp: torch.Tensor, state: dict | None = None) -> torch.Tensor:
        """filter=hmm on frame log-posteriors [T,C] of one trial: a hidden Markov model whose emissions are the
        network's posteriors over the gestures the training users performed (a gesture never seen in training
        is never output) and whose transitions are the training users' at the model's rate, weighted by
        task.options.filter_weight (0: no memory; 1: the full transition model). Online (causal): forward
        filtering, each frame from frames up to it (`state` carries the last frame's belief when streaming);
        offline: the Viterbi path, as one-hot log-probabilities."""
        emit = logp.masked_fill(self.log_prior < UNSEEN, float("-inf"))
        trans = self.options.filter_weight * self.log_trans
        if not self.net.causal:
            back, score = [], emit[0] - torch.logsumexp(emit[0], -1)
            for t in range(1, len(emit)):
                cand = score[:, None] + trans  # [from, to]
                score, arg = cand.max(0)
                score = score + emit[t]
                back.append(arg)
            path = [int(score.argmax())]
            for arg in reversed(back):
                path.append(int(arg[path[-1]]))
            idx = torch.tensor(path[::-1])
            return torch.full_like(logp, float("-inf")).scatter_(-1, idx[:, None], 0.0)
        out, alpha = [], None if state is None else state.get("alpha")
        for t in range(len(emit)):
            a = emit[t] if alpha is None else torch.logsumexp(alpha[:, None] + trans, 0) + emit[t]
            alpha = a - torch.logsumexp(a, -1)
            out.append(alpha)
        if state is not None:
            state["alpha"] = alpha
        return torch.stack(out)

    def describe(self, out: dict) -> str:
        return f"{self.class_names[out['gesture']]} p={out['probs'].max():.2f}"
