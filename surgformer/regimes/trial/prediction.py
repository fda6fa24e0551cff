"""Gesture prediction with a whole-trial model: the duration head's loss and decoding, the cascade's forecasts,
export and the stream step (the task's own parts: surgformer/tasks/prediction.py)."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torchmetrics import MeanMetric

from surgformer import forecasts, segmental
from surgformer.errors import ConfigError
from surgformer.models.ensemble import mean_posterior
from surgformer.regimes.trial import TrialRegime, pad
from surgformer.tasks import prediction as pred
from surgformer.tasks.context import ContextState, gesture_context, segment_starts
from surgformer.tasks.prediction import GesturePrediction, futures, mixture_logprobs


def next_gestures(g: torch.Tensor, length: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """[B,T] labels -> [B,T] the gesture after each frame's own, wherever it starts in the row (-1 where the row,
    its first `length` frames, ends first), and [B,T] the samples until it starts (to the row's end for its
    last segment, as forecasts.segments_of counts them)."""
    B, T = g.shape
    t = torch.arange(T, device=g.device).expand(B, T)
    starts = torch.where(F.pad(g[:, 1:] != g[:, :-1], (1, 0), value=False), t, T)  # a segment's first frame
    after = F.pad(starts.flip(1).cummin(1).values.flip(1)[:, 1:], (0, 1), value=T)  # the first one after t
    nxt = torch.where(after < length[:, None], g.gather(1, after.clamp(max=T - 1)), -1)
    return nxt, torch.minimum(after, length[:, None]) - t


def elapsed(g: torch.Tensor) -> torch.Tensor:
    """[...,T] labels -> [...,T] the samples each frame's gesture had lasted before it in its row (0 at a segment's
    first frame), as forecasts.segments_of counts them."""
    return torch.arange(g.shape[-1], device=g.device) - segment_starts(g)


class TrialPrediction(TrialRegime, GesturePrediction):
    """At every frame t, from the kinematics and the gestures of the trial so far (with how long the current
    one has lasted, the one before it and the trial's progress), G[t+1..t+T_pred]; `head=auto` is the duration
    head: for each future step, the chance that the current gesture has ended and which gesture comes next."""

    HEAD = "duration"

    @classmethod
    def resolve(cls, options, ensemble):
        options = super().resolve(options, ensemble)
        if ensemble > 1 and options.head != "duration":
            raise ConfigError("ensemble > 1 for gesture_pred needs task.options.head=duration (the default)")
        return options

    @classmethod
    def trial_dims(cls, shape):
        P, C = shape.spec.pred, shape.n_classes
        return shape.n_feat + 2 * C + 2, (P + C if shape.options.head == "duration" else P * C)

    def make_metrics(self):
        return {"acc": MeanMetric()}

    def combine_members(self, outs):
        """The members' chances that the current gesture goes on to each step (after the hold prior), averaged
        (and the hazards that give them), and their next-gesture distributions, averaged."""
        P, shift = self.spec.pred, 0.0 if self.hold is None else self.hold
        h = torch.stack([o[..., :P] for o in outs]) - shift
        log_s = torch.logsumexp(F.logsigmoid(-h).cumsum(-1), 0) - math.log(len(outs))  # mean survival, log
        log_stay = (log_s - F.pad(log_s[..., :-1], (1, 0))).clamp(max=-1e-7)  # log(1 - hazard) of each step
        hazard = torch.log(-torch.expm1(log_stay)) - log_stay + shift  # its logit, before the hold prior
        return torch.cat([hazard, mean_posterior([o[..., P:] for o in outs])], -1)

    def trial_outputs(self, batch, g: torch.Tensor | None = None) -> list[torch.Tensor]:
        """Every stage's outputs [B,T,...] from current gestures g (default: the batch's)."""
        g = batch["g"] if g is None else g
        x = torch.cat([batch["k"], gesture_context(g, batch["start"], self.hz, self.n_classes)], -1)
        return self.net(x, batch["mask"])

    def trial_logprobs(self, batch, g: torch.Tensor | None = None) -> list[torch.Tensor]:
        """log-probabilities [B,T,T_pred,C] of every stage, from current gestures g (default: the batch's)."""
        g = batch["g"] if g is None else g
        since = elapsed(g)  # once for every stage
        return [self.logprobs(y, g, since) for y in self.trial_outputs(batch, g)]

    def duration_logits(self, y: torch.Tensor, g: torch.Tensor, since: torch.Tensor) -> tuple[torch.Tensor,
                                                                                            torch.Tensor]:
        """The duration head's outputs [..., d_out] -> its change logits [..., T_pred] and next-gesture logits
        [..., C]: the hold offset taken off, and with baseline_prior the training users' hazard and transitions
        (gestures g that have lasted `since` samples) plus the head's correction (times correction_scale at test
        time)."""
        P = self.spec.pred
        hazard = y[..., :P] if self.hold is None else y[..., :P] - self.hold
        nxt = y[..., P: P + self.n_classes]
        if not self.options.baseline_prior:
            return hazard, nxt
        h0, q0 = self.prior_logits(g, since)
        s = 1.0 if self.training else self.options.correction_scale  # shrunk toward them at test time
        return h0 + s * hazard, q0 + s * nxt

    def logprobs(self, y: torch.Tensor, g: torch.Tensor, since: torch.Tensor | None = None) -> torch.Tensor:
        """[..., d_out] outputs and current gestures g [...] -> [..., T_pred, C]. `since`: the samples each
        current gesture had lasted before (default: counted along g's last axis, a trial's frames)."""
        P = self.spec.pred
        if self.head == "duration":  # hold_prior: a learned offset that makes "the gesture goes on" the start
            hazard, nxt = self.duration_logits(y, g, elapsed(g) if since is None else since)
            # a test-time calibration, never trained against
            T = 1.0 if self.training else self.options.change_temperature
            return mixture_logprobs(torch.cat([hazard, self.restrict(nxt)], -1), g, P, T)
        logits = self.restrict(y.unflatten(-1, (P, self.n_classes)))
        if self.hold is not None:
            logits = logits + self.hold * self.onehot(g)[..., None, :]
        return logits.log_softmax(-1)

    def scored(self, batch) -> torch.Tensor:
        """[B,T]: the frames whose whole future lies in the trial (trained on; scored where a window ends)."""
        T = batch["g"].shape[1]
        return torch.arange(T, device=batch["g"].device)[None] + self.spec.pred < batch["length"][:, None]

    def loss(self, batch, outputs=None, logps=None):
        """The negative log-likelihood of each frame's T_pred future labels, every stage; with next_weight, plus
        that weight times the next gesture's (every frame whose next gesture lies in the row).
        `outputs` / `logps`: the stages' outputs and log-probabilities where the caller has them already."""
        g, since = batch["g"], elapsed(batch["g"])
        ys = outputs if outputs is not None else self.trial_outputs(batch)
        logps = logps if logps is not None else [self.logprobs(y, g, since) for y in ys]
        target, ok = futures(g, self.spec.pred), self.scored(batch)
        loss = sum(-lp.gather(-1, target[..., None])[..., 0].sum(-1)[ok].mean() for lp in logps)
        nxt, _ = next_gestures(g, batch["length"])
        has, w = nxt >= 0, self.options.next_weight
        if w and has.any():
            lq = [pred.next_logprobs(self.restrict(self.duration_logits(y, g, since)[1]), g) for y in ys]
            loss = loss + w * sum(-q.gather(-1, nxt.clamp(min=0)[..., None])[..., 0][has].mean() for q in lq)
        return loss

    def decide(self, logp: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """The forecast distribution [..., T_pred, C] that labels are read from: with task.options.switch_margin
        m, the current gesture's probability is raised by m (then renormalised), so a change is predicted only
        where the model is that much surer of it than of the gesture going on (chosen on validation trials)."""
        margin = self.options.switch_margin
        if not margin:
            return logp
        p = logp.exp() + margin * self.onehot(g)[..., None, :]
        return (p / p.sum(-1, keepdim=True)).log()

    def evaluate(self, batch, stage, batch_idx):
        ys = self.trial_outputs(batch)
        since = elapsed(batch["g"])
        logps = [self.logprobs(y, batch["g"], since) for y in ys]
        decided = self.decide(logps[-1], batch["g"])
        labels, target = decided.argmax(-1), futures(batch["g"], self.spec.pred)
        for j, n in enumerate(batch["length"].tolist()):
            t = self.trial_windows(n)
            if len(t):
                self.metrics[stage]["acc"].update((labels[j, t] == target[j, t]).float().mean(), len(t))
        self.keep_trials(stage, batch, probs=decided.exp(), raw=logps[-1].exp())
        return self.loss(batch, ys, logps)

    def window_probs(self, dm) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The tested windows' starts (global sample index) and their forecast distributions [N, T_pred, C] (the
        ones its labels are read from, after switch_margin, and the model's own)."""
        rows = [(i, v, self.trial_windows(len(v["probs"]))) for i, v in sorted(self.test_outputs().items())]
        back = self.spec.lead  # a window's start, from its last observed sample
        starts = np.concatenate([dm.seqs.offsets[i] + t - back for i, _, t in rows])
        return (starts, *(np.concatenate([v[k][t] for _, v, t in rows]) for k in ("probs", "raw")))

    def trial_labels(self, dm):
        out = {}
        for i, v in sorted(self.test_outputs().items()):
            n = len(v["probs"])
            t = self.trial_windows(n)
            frames = t[:, None] + 1 + np.arange(self.spec.pred)
            online, offline = segmental.frame_labels(frames, v["probs"][t], n)
            true = dm.seqs.labels[dm.seqs.rows(i)]
            m = {f"{mode}/{k}": val for mode, lab in (("online", online), ("offline", offline))
                 for k, val in segmental.trial_metrics(lab, true, self.background).items()}
            out[dm.seqs.names[i]] = {"online": online, "offline": offline, "ground truth": true, "metrics": m,
                                     "hz": dm.hz}
        return out

    def forecast(self, dm, current: dict[int, np.ndarray] | None = None) -> dict[int, np.ndarray]:
        """Each test trial's forecast [n, T_pred] at every sample that ends a window (its last observed one;
        NONE elsewhere), fed the ground-truth current gestures (current=None) or `current` (per trial, labels at
        this model's rate): a window whose observed samples lack an estimate (NONE) gets none."""
        return self.forecast_windows(dm, current)[0]

    @torch.no_grad()
    def forecast_windows(self, dm, current: dict[int, np.ndarray] | None = None):
        """forecast()'s labels per trial, and the forecast windows' starts (global sample index) with their
        distributions [N, T_pred, C] (after switch_margin, and the model's own), as window_probs gives them."""
        P, none = self.spec.pred, segmental.NONE
        out = {i: np.full((dm.seqs.length(i), P), none) for i in dm.trial_split.test}
        starts, decided, raw = [], [], []
        back = self.spec.lead  # a window's start, from its last observed sample
        for batch in dm.test_dataloader():
            g = batch["g"] if current is None else pad([current[int(tr)] for tr in batch["trial"]], none)
            y = self.trial_outputs(batch, g.clamp(min=0))[-1]
            logp = self.logprobs(y, g.clamp(min=0))
            probs = self.decide(logp, g.clamp(min=0)).exp()
            labels = probs.argmax(-1).numpy()
            for j, (tr, n) in enumerate(zip(batch["trial"].tolist(), batch["length"].tolist())):
                known = self.spec.fully_known((g[j, :n] >= 0).numpy())  # window all estimated
                t = self.trial_windows(n)
                t = t[known[t]]
                out[tr][t] = labels[j, t]
                starts.append(dm.seqs.offsets[tr] + t - back)
                decided.append(probs[j, t].numpy())
                raw.append(logp[j, t].exp().numpy())
        return out, *(np.concatenate(x) for x in (starts, decided, raw))

    def export_inputs(self, batch=2):
        return (torch.randn(batch, self.spec.obs, self.n_feat),
                torch.randint(0, self.n_classes, (batch, self.spec.obs)),
                torch.ones(batch, self.spec.obs, dtype=torch.bool))

    def export_forward(self, k, g, mask):
        """(k [B,T,F], g [B,T], mask [B,T]) -> log-probabilities [B,T,T_pred,16] of the frames each row's
        forecast covers."""
        batch = {"k": k, "mask": mask, "start": torch.zeros_like(k[:, 0, 0], dtype=torch.long)}
        return self.trial_logprobs(batch, g)[-1]

    def stream_frame_input(self, state, k, p, gesture=None, future=None):
        if "context" not in state:  # the gesture context, and the surgeon's pace over the finished segments
            kept = self.kept_durations()
            mean = forecasts.mean_durations(kept, self.n_classes)
            state |= {"context": ContextState(self.hz, self.n_classes), "kept": kept,
                      "pace": forecasts.Pace(mean, self.options.pace_prior_s * self.hz)}
        ctx, g = state["context"], int(gesture)
        if ctx.cur is not None and g != ctx.cur:
            state["pace"].finish(ctx.cur, ctx.t - ctx.since)
        x = ctx.step(g)
        state["g"], state["since"] = [g], ctx.t - 1 - ctx.since
        return torch.cat([k, x])[None]

    def stream_output(self, y, state):
        g, since = torch.tensor(state["g"]), torch.tensor([state["since"]])
        logp = self.logprobs(y, g, since)
        lp = self.decide(logp, g)[0]
        out = {"future_gestures": lp.argmax(-1).numpy(), "probs": lp.exp().numpy()}
        if self.head != "duration":
            return out
        # what comes next however far off, and when, as forecast_scores reads the curve
        log_q = pred.next_logprobs(self.restrict(self.duration_logits(y, g, since)[1]), g)[0].numpy()
        out["gesture_after"] = int((log_q + self.next_prior(state["g"])[0]).argmax())
        if state["kept"]:  # (an older checkpoint kept no training durations)
            stay = logp[0, :, state["g"][0]].exp().numpy()[None]
            rem = forecasts.time_to_change(stay, np.array(state["g"]), np.array([state["since"]]),
                                      np.array([state["pace"].ratio()]), state["kept"], pred.TIME_CAP_S * self.hz)[0]
            out["time_to_change_s"] = round(float(rem) / self.hz, 3)
        return out
