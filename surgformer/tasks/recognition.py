"""Gesture recognition: the current gesture of every frame, from the kinematics.

The task's own: its options, the training users' gesture transitions (for the HMM filter), the HMM filter
itself, the headline and test-time options. How a window model decodes (the paper's autoregressive decoder,
beam search, the parallel decoder) and how a whole-trial model is trained and scored at 30 Hz live in
surgformer/regimes/window.py and trial.py."""

from __future__ import annotations

import numpy as np
import torch

from surgformer.data.windows import WindowSpec, samples
from surgformer.errors import ConfigError
from surgformer.tasks.base import TaskModule
from surgformer.tasks.gestures import GestureTask

FILTERS = ("none", "hmm")
STARTS = ("random", "zeros", "learned")
UNSEEN = -30.0  # log-prior below which a gesture counts as never seen in training


class GestureRecognition(GestureTask):
    """K[t+1..t+T] -> G[t+1..t+T]. The keyword defaults are the paper's recipe (autoregressive decoder, random
    start, greedy); conf/task/gesture_recog.yaml sets the recommended model, +experiment=paper_recog_* the
    paper's. Window models: `decoder` (autoregressive | parallel), `start`, `scheduled_sampling`, `beam`;
    whole-trial models: `smoothing` (MS-TCN's truncated smoothing loss), `filter` (none | hmm) and
    `filter_weight`. An option of the other regime at its default is not used; set, it is a config error."""

    NAME = "gesture_recog"
    ONLINE_ONLY = False
    PAST = 1
    REFIT_STATE = TaskModule.REFIT_STATE + ("log_trans", "log_prior")

    def __init__(self, start: str = "random", decoder: str = "autoregressive", scheduled_sampling: float = 0.0,
                 beam: int = 1, smoothing: float = 0.15, filter: str = "none", filter_weight: float = 0.5, **kw):
        if filter not in FILTERS:
            raise ConfigError(f"task.options.filter must be one of {FILTERS}, got {filter!r}")
        if decoder not in ("autoregressive", "parallel"):
            raise ConfigError(f"task.options.decoder must be autoregressive or parallel, got {decoder!r}")
        if start not in STARTS:
            raise ConfigError(f"task.options.start must be random, zeros or learned, got {start!r}")
        if not 0.0 <= scheduled_sampling <= 1.0 or int(beam) < 1:
            raise ConfigError(f"task.options.scheduled_sampling must be in [0, 1] and beam >= 1, got "
                              f"{scheduled_sampling}, {beam}")
        super().__init__(start=start, decoder=decoder, scheduled_sampling=scheduled_sampling, beam=beam,
                         smoothing=smoothing, filter=filter, filter_weight=filter_weight, **kw)
        self.filter, self.filter_weight = filter, float(filter_weight)
        self.start, self.p_sample, self.smoothing = start, float(scheduled_sampling), float(smoothing)
        # the training users' gesture transitions at the model's rate (log), for filter=hmm
        self.register_buffer("log_trans", torch.zeros(self.n_classes, self.n_classes))
        self.register_buffer("log_prior", torch.zeros(self.n_classes))

    autoregressive = False  # the window regime's Transformer decoder fed its own labels

    @classmethod
    def window(cls, hz, t_obs, t_pred):
        return WindowSpec(cls.PAST, samples(t_obs, hz), 0)

    def check_test_option(self, key: str, value) -> None:
        if key == "filter" and value not in FILTERS:
            raise ConfigError(f"filter must be one of {FILTERS}, got {value!r}")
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
            y = dm.seqs.labels[dm.seqs.offsets[i]: dm.seqs.offsets[i + 1]]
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
        trans = self.filter_weight * self.log_trans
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
        return f"G{out['gesture']} p={out['probs'].max():.2f}"
