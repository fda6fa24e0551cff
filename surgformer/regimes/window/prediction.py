"""Gesture prediction with a window model: one pass over the window, the cascade's forecasts, export and the
stream step (the task's own parts: surgformer/tasks/prediction.py)."""

from __future__ import annotations

import numpy as np
import torch

from surgformer import segmental
from surgformer.errors import ConfigError
from surgformer.regimes.window import WindowRegime, gesture_metrics
from surgformer.tasks.base import ce_sum
from surgformer.tasks.prediction import GesturePrediction


class WindowPrediction(WindowRegime, GesturePrediction):
    """K[t+1..t+T_obs] and current G[t+1..t+T_obs] -> future G[t+T_obs+1..t+T_obs+T_pred], one pass (the
    paper); `head=auto` is the classifier (a window has no duration to read)."""

    # the test-time options it has no use for
    DURATION_ONLY = ("switch_margin", "change_temperature", "pace_prior_s", "correction_scale")

    @classmethod
    def resolve(cls, options, ensemble):
        if options.head == "duration":
            raise ConfigError("task.options.head=duration needs a whole-trial model (model=mstcn, ...)")
        return super().resolve(options, ensemble)

    def check_test_option(self, key, value):
        if key in self.DURATION_ONLY:
            raise ConfigError(f"{key} changes the whole-trial predictors' duration head, not a window model's")

    @property
    def FIRST_OUTPUT(self) -> int:
        return self.spec.obs

    @classmethod
    def dims(cls, shape):
        return shape.n_feat, shape.n_classes, shape.n_classes

    def make_metrics(self):
        return gesture_metrics(self.n_classes)

    def forward_batch(self, batch):
        logits = self.net(batch["k"], self.onehot(batch["g_obs"]))
        if self.hold is not None:
            logits = logits + self.hold * self.onehot(batch["g_obs"][:, -1:])
        return self.restrict(logits)

    def loss(self, batch):
        return ce_sum(self.forward_batch(batch), batch["g_fut"])

    def evaluate(self, batch, stage, batch_idx):
        logits, y = self.forward_batch(batch), batch["g_fut"]
        self.metrics[stage]["acc"].update(logits.argmax(-1).flatten(), y.flatten())
        self.keep(stage, batch, pred=logits.argmax(-1)[:, -1], true=y[:, -1], probs=logits.softmax(-1))
        return ce_sum(logits, y)

    def forecast(self, dm, current: dict[int, np.ndarray] | None = None) -> dict[int, np.ndarray]:
        """Each test trial's forecast [n, T_pred] at every sample that ends a window (NONE elsewhere), fed the
        ground-truth current gestures (current=None) or `current` (per trial, labels at this model's rate): a
        window whose observed samples lack an estimate (NONE) gets none."""
        return self.forecast_windows(dm, current)[0]

    @torch.no_grad()
    def forecast_windows(self, dm, current: dict[int, np.ndarray] | None = None):
        """forecast()'s labels per trial, and the forecast windows' starts with their distributions [N, T_pred, C]
        (twice, as window_probs gives them: no test-time option changes them here)."""
        P, obs = self.spec.pred, self.spec.obs
        out = {i: np.full((dm.seqs.length(i), P), segmental.NONE)
               for i in dm.trial_split.test}
        starts, probs = [], []
        for batch in dm.test_dataloader():
            rows = list(zip(batch["trial"].tolist(), batch["t"].tolist()))
            g = batch["g_obs"] if current is None else torch.stack([
                torch.from_numpy(current[tr][t: t + obs]) for tr, t in rows])
            p = self.forward_batch(dict(batch, g_obs=g.clamp(min=0))).softmax(-1)
            labels = p.argmax(-1).numpy()
            for j, (tr, t) in enumerate(rows):
                if (g[j] >= 0).all():
                    out[tr][t + obs - 1] = labels[j]
                    starts.append(dm.seqs.offsets[tr] + t - dm.spec.past)
                    probs.append(p[j].numpy())
        probs = np.stack(probs) if probs else np.zeros((0, P, self.n_classes), dtype=np.float32)
        return out, np.asarray(starts, dtype=np.int64), probs, probs

    def window_probs(self, dm) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The tested windows' starts (global sample index) and their forecast distributions [N, T_pred, C]: the
        ones its labels are read from, and the model's own (the same here: no test-time option changes them)."""
        out = self.test_outputs()
        starts = dm.seqs.offsets[out["trial"]] + out["t"] - dm.spec.past
        return starts, out["probs"], out["probs"]

    def export_inputs(self, batch=2):
        return (torch.randn(batch, self.spec.obs, self.n_feat),
                torch.randint(0, self.n_classes, (batch, self.spec.obs)))

    def export_forward(self, k, g):
        """(k [B,T,F], g_obs [B,T]) -> logits [B,T_pred,16]."""
        return self.forward_batch({"k": k, "g_obs": g})

    def stream_window(self, net, k, context):
        logits = net(k, context["g"])[0]
        return {"future_gestures": logits.argmax(-1).numpy(), "probs": logits.softmax(-1).numpy()}
