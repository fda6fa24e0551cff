"""Gesture recognition with a whole-trial model: training, 30 Hz scoring, the cascade's online labels,
annotate's posteriors, export and the stream step (the task's own parts: surgformer/tasks/recognition.py)."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torchmetrics import MeanMetric

from surgformer import segmental
from surgformer.errors import ConfigError
from surgformer.models.ensemble import mean_posterior
from surgformer.regimes.trial import TrialRegime
from surgformer.tasks.gestures import hold, window_accuracy
from surgformer.tasks.recognition import GestureRecognition


class TrialRecognition(TrialRegime, GestureRecognition):
    """One label per frame from the trial so far (online) or the whole trial (offline); cross-entropy plus
    MS-TCN's truncated smoothing loss (task.options.smoothing). Outputs are held to 30 Hz and scored on the
    window models' windows."""

    REFINE = "softmax"  # an MS-TCN refinement stage reads the previous stage's class probabilities

    @classmethod
    def trial_dims(cls, shape):
        return shape.n_feat, shape.n_classes

    def combine_members(self, outs):
        return mean_posterior(outs)  # the members' frame posteriors, averaged

    def make_metrics(self):  # window accuracy and frame accuracy at 30 Hz, computed per trial
        return {"acc": MeanMetric(), "frame_acc": MeanMetric()}

    def loss(self, batch, outputs=None):
        """Cross-entropy over real frames plus MS-TCN's truncated smoothing loss (tau 4), every stage."""
        g, mask = batch["g"], batch["mask"]
        outputs = outputs if outputs is not None else self.net(batch["k"], mask)
        total = 0.0
        pairs = mask[:, 1:] & mask[:, :-1]
        for y in outputs:
            total = total + F.cross_entropy(y[mask], g[mask])
            if self.options.smoothing:
                lp = y.log_softmax(-1)
                d = (lp[:, 1:] - lp[:, :-1].detach()).pow(2).clamp(max=16.0).mean(-1)
                total = total + self.options.smoothing * d[pairs].mean()
        return total

    def evaluate(self, batch, stage, batch_idx):
        outputs = self.net(batch["k"], batch["mask"])
        y = self.restrict(outputs[-1])
        probs = y.softmax(-1)
        if self.options.filter == "hmm":
            probs = probs.clone()
            for j, n in enumerate(batch["length"].tolist()):
                probs[j, :n] = self.hmm(y[j, :n].log_softmax(-1)).exp()
        m, step = self.metrics[stage], self.rate_step
        for j, (n, true30) in enumerate(zip(batch["length"].tolist(), batch["g30"])):
            labels = hold(probs[j, :n].argmax(-1).cpu().numpy(), step, len(true30))
            correct = labels == true30
            acc, windows = window_accuracy(correct, self.PAST, self.spec.obs * step)  # the 30 Hz windows
            if windows:
                m["acc"].update(torch.tensor(acc), windows)
            m["frame_acc"].update(torch.tensor(correct.mean()), len(correct))
        self.keep_trials(stage, batch, probs=probs)
        return self.loss(batch, outputs)

    def baselines(self, dm):
        """Majority class of the training frames and the previous frame's true label (an oracle: it bounds a
        teacher-forced decoder, not a model), on the 30 Hz windows the outputs are scored on."""
        majority = np.bincount(np.concatenate([dm.data.trials[i].labels for i in dm.trial_split.train]),
                               minlength=self.n_classes).argmax()
        hits = {"majority": [], "previous_frame_teacher_forced": []}
        for i in dm.trial_split.test:
            y = dm.data.trials[i].labels
            for name, guess in (("majority", np.full_like(y, majority)),
                                ("previous_frame_teacher_forced", np.r_[y[:1], y[:-1]])):
                hits[name].append(window_accuracy(guess == y, self.PAST, self.spec.obs * self.rate_step))
        return {f"baseline/{k}/acc": float(sum(a * n for a, n in v) / max(1, sum(n for _, n in v)))
                for k, v in hits.items()}

    def online_labels(self, dm) -> dict[int, np.ndarray]:
        """Each test trial's labels as known live (frame f from frames up to f), at the model's rate: what the
        cascade feeds the next stage."""
        if not self.net.causal or self.lookahead:
            raise ConfigError("the cascade needs an online recogniser (model.causal=true, model.lookahead_s=0)")
        return {t: v["probs"].argmax(-1) for t, v in self.test_outputs().items()}

    def trial_labels(self, dm):
        mode = "online" if self.net.causal else "offline"
        out = {}
        for t, v in sorted(self.test_outputs().items()):
            true = dm.data.trials[t].labels
            labels = hold(v["probs"].argmax(-1), self.rate_step, len(true))
            metrics = {f"{mode}/{k}": val for k, val in segmental.trial_metrics(labels, true, self.background).items()}
            out[dm.seqs.names[t]] = {mode: labels, "ground truth": true, "metrics": metrics, "hz": 30}
        return out

    def timeline_title(self) -> str:
        if self.lookahead:
            return f"recognition, {self.lookahead / self.hz:g} s late (frames up to that much after each one)"
        return "recognition, " + ("online (frames up to each one)" if self.net.causal else "offline (whole trial)")

    @torch.no_grad()
    def frame_posteriors(self, kin: np.ndarray) -> np.ndarray:
        """A recording's raw 30 Hz kinematics [n,76] -> posteriors [n,16] at 30 Hz (online: each frame's from
        the frames up to it; offline: from the whole recording), held between samples, HMM-filtered if set."""
        step = self.rate_step
        k, _ = self.normalise_frame(torch.from_numpy(np.asarray(kin[::step], dtype=np.float32)))
        logits = self.restrict(self.net(k[None], torch.ones(1, len(k), dtype=torch.bool))[-1][0])
        probs = self.hmm(logits.log_softmax(-1)).exp() if self.options.filter == "hmm" else logits.softmax(-1)
        return np.repeat(probs.numpy(), step, 0)[: len(kin)]

    def export_inputs(self, batch=2):
        return torch.randn(batch, self.spec.obs, self.n_feat), torch.ones(batch, self.spec.obs, dtype=torch.bool)

    def export_forward(self, k, mask):
        """(k [B,T,F], mask [B,T]) -> logits [B,T,16]."""
        return self.restrict(self.net(k, mask)[-1])

    def stream_frame_input(self, state, k, p, gesture=None, future=None):
        return k[None]

    def step_outputs(self, y):
        """An exported streaming step's outputs (surgformer.export --step): logits and posterior, unfiltered."""
        y = self.restrict(y)
        return y, y.softmax(-1)

    def stream_output(self, y, state):
        y = self.restrict(y)
        probs = y[0].softmax(-1)
        if self.options.filter == "hmm":
            probs = self.hmm(y[:1].log_softmax(-1), state)[0].exp()
        return {"gesture": int(probs.argmax()), "probs": probs.numpy()}
