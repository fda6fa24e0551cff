"""The whole-trial regime: a model that reads the trial so far (online, causal) or the whole trial (offline) and
gives an output per frame (MS-TCN, the long-context Transformer, the trial LSTM).

What differs from a window model lives here, in one place: padded and masked batches of whole trials
(TrialDataModule), a constant learning rate, per-trial test outputs scored on the window models' windows,
30 Hz labels, the cascade's per-frame forecasts and the streaming adapter (the model's own state, one step a
sample). `TrialRegime` is the generic part; each task's trial class below holds how that task's inputs and
outputs meet a per-frame model.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torchmetrics import MeanMetric

from surgformer import forecasts, segmental
from surgformer.data.datamodule import TrialDataModule
from surgformer.errors import ConfigError
from surgformer.metrics import trajectory_errors
from surgformer.models import build_trial_model, lookahead_samples
from surgformer.models.ensemble import Ensemble, mean_output, mean_posterior
from surgformer.tasks import prediction as pred
from surgformer.tasks.context import ContextState, gesture_context
from surgformer.tasks.gestures import class_probabilities, hold, window_accuracy
from surgformer.tasks.prediction import GesturePrediction, futures, mixture_logprobs
from surgformer.tasks.recognition import GestureRecognition
from surgformer.tasks.trajectory import TrajectoryPrediction, diff


class TrialRegime:
    """Mixed in before a task: the whole-trial model, its data, optimiser, kept outputs and streaming."""

    REGIME = "trial"
    REFINE = None  # what an MS-TCN refinement stage reads of the previous stage's output (None: the output)

    def trial_dims(self) -> tuple[int, int]:
        """Input and output width per frame."""
        raise NotImplementedError

    def build_net(self):
        ahead = lookahead_samples(self.model_cfg, self.hz)  # None: offline
        if self.ONLINE_ONLY and ahead != 0:
            raise ConfigError(f"{self.NAME} forecasts frames it has not seen: its whole-trial model must be "
                              "causal (model.causal=true, model.lookahead_s=0)")
        self.lookahead = ahead or 0  # samples each label comes late (model.lookahead_s; 0 online or offline)
        d_in, d_out = self.trial_dims()
        nets = [build_trial_model(self.model_cfg, d_in, d_out, self.hz, self.REFINE) for _ in range(self.ensemble)]
        return nets[0] if len(nets) == 1 else Ensemble(nets, self.combine_members)

    def combine_members(self, outs: list[torch.Tensor]) -> torch.Tensor:
        """An ensemble's output from its members' (each [..., d_out]), in the same layout."""
        raise NotImplementedError

    def check_widths(self, d_enc: int, d_dec: int) -> None:
        """task.d_enc / d_dec size the window Transformer's head-count grids; a whole-trial model has none."""

    def make_datamodule(self, cv: dict, seed: int, **data):
        for key in ("t_obs", "t_pred"):  # the window spec holds them
            data.pop(key, None)
        return TrialDataModule(self.spec, cv=cv, seed=seed, **data)

    def configure_optimizers(self):
        o = self.optim  # few steps an epoch (a batch is a few trials): a constant rate, as MS-TCN
        return torch.optim.Adam(self.parameters(), lr=o["lr"], betas=tuple(o["betas"]), eps=o["eps"],
                                weight_decay=o["weight_decay"], foreach=True)

    def keep_trials(self, stage: str, batch, **arrays) -> None:
        """Each test trial's outputs [length, ...] (unpadded), kept as numpy per trial."""
        if stage != "test":
            return
        for j, (trial, n) in enumerate(zip(batch["trial"].tolist(), batch["length"].tolist())):
            self.outputs[trial] = {k: v[j, :n].detach().cpu().numpy() for k, v in arrays.items()}

    def test_outputs(self) -> dict:
        return self.outputs

    def trial_windows(self, n: int) -> np.ndarray:
        """Index (at the model's rate) of the last observed sample of every window of one trial of n samples:
        whole-trial outputs are scored on exactly the windows the window models see."""
        s = self.spec
        return np.arange(n - s.span + 1) + s.past + s.obs - 1

    def stream_adapter(self, jit: bool = True, start_seed: int = 0):
        return TrialAdapter(self)

    def stream_frames(self, n: int, window_frames: int) -> int:
        """Frames of an n-frame trial a latency benchmark streams: all (the work per frame must stay bounded)."""
        return n


class TrialAdapter:
    """Streaming a whole-trial online model: its streaming state; one step per sample, from the trial's first."""

    def __init__(self, module):
        self.m, self.late = module, module.lookahead
        self.reset()

    def reset(self) -> None:
        self.state, self.task_state, self.samples = self.m.net.stream_state(), {}, 0

    def step(self, k, p, gesture, future):
        """This sample's output; with model.lookahead_s, the label of the sample L before (None for the first L)."""
        x = self.m.stream_frame_input(self.task_state, k, p, gesture, future)
        out = self.m.stream_output(self.m.net.stream_step(x, self.state), self.task_state)
        if not self.late:
            return out
        self.samples += 1
        return None if self.samples <= self.late else {**out, "late_s": self.late / self.m.hz}


class TrialRecognition(TrialRegime, GestureRecognition):
    """One label per frame from the trial so far (online) or the whole trial (offline); cross-entropy plus
    MS-TCN's truncated smoothing loss (task.options.smoothing). Outputs are held to 30 Hz and scored on the
    window models' windows."""

    REFINE = staticmethod(class_probabilities)

    def trial_dims(self):
        return self.n_feat, self.n_classes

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
            metrics = {f"{mode}/{k}": val for k, val in segmental.trial_metrics(labels, true).items()}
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

    def stream_output(self, y, state):
        y = self.restrict(y)
        probs = y[0].softmax(-1)
        if self.options.filter == "hmm":
            probs = self.hmm(y[:1].log_softmax(-1), state)[0].exp()
        return {"gesture": int(probs.argmax()), "probs": probs.numpy()}


def pad(rows: list[np.ndarray], value: int) -> torch.Tensor:
    """Label arrays of different lengths -> [B, longest] int64, padded with `value`."""
    out = torch.full((len(rows), max(len(r) for r in rows)), value, dtype=torch.long)
    for j, r in enumerate(rows):
        out[j, : len(r)] = torch.from_numpy(np.asarray(r, dtype=np.int64))
    return out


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


class TrialPrediction(TrialRegime, GesturePrediction):
    """At every frame t, from the kinematics and the gestures of the trial so far (with how long the current
    one has lasted, the one before it and the trial's progress), G[t+1..t+T_pred]; `head=auto` is the duration
    head: for each future step, the chance that the current gesture has ended and which gesture comes next."""

    HEAD = "duration"

    def resolve(self, options):
        options = super().resolve(options)
        if self.ensemble > 1 and options.head != "duration":
            raise ConfigError("ensemble > 1 for gesture_pred needs task.options.head=duration (the default)")
        return options

    def trial_dims(self):
        P, C = self.spec.pred, self.n_classes
        return self.n_feat + 2 * C + 2, (P + C if self.head == "duration" else P * C)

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
        return [self.logprobs(y, g) for y in self.trial_outputs(batch, g)]

    def logprobs(self, y: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        P = self.spec.pred
        if self.head == "duration":  # hold_prior: a learned offset that makes "the gesture goes on" the start
            hazard = y[..., :P] if self.hold is None else y[..., :P] - self.hold
            # a test-time calibration, never trained against
            T = 1.0 if self.training else self.options.change_temperature
            return mixture_logprobs(torch.cat([hazard, self.restrict(y[..., P: P + self.n_classes])], -1), g, P, T)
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
        g = batch["g"]
        ys = outputs if outputs is not None else self.trial_outputs(batch)
        logps = logps if logps is not None else [self.logprobs(y, g) for y in ys]
        target, ok = futures(g, self.spec.pred), self.scored(batch)
        loss = sum(-lp.gather(-1, target[..., None])[..., 0].sum(-1)[ok].mean() for lp in logps)
        nxt, _ = next_gestures(g, batch["length"])
        has, P, C = nxt >= 0, self.spec.pred, self.n_classes
        w = self.options.next_weight
        if w and has.any():
            lq = [pred.next_logprobs(self.restrict(y[..., P: P + C]), g) for y in ys]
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
        logps = [self.logprobs(y, batch["g"]) for y in ys]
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
        back = self.spec.past + self.spec.obs - 1  # a window's start, from its last observed sample
        starts = np.concatenate([dm.seqs.offsets[i] + t - back for i, _, t in rows])
        return (starts, *(np.concatenate([v[k][t] for _, v, t in rows]) for k in ("probs", "raw")))

    def trial_labels(self, dm):
        out = {}
        for i, v in sorted(self.test_outputs().items()):
            n = len(v["probs"])
            t = self.trial_windows(n)
            frames = t[:, None] + 1 + np.arange(self.spec.pred)
            online, offline = segmental.frame_labels(frames, v["probs"][t], n)
            true = dm.seqs.labels[dm.seqs.offsets[i]: dm.seqs.offsets[i + 1]]
            m = {f"{mode}/{k}": val for mode, lab in (("online", online), ("offline", offline))
                 for k, val in segmental.trial_metrics(lab, true).items()}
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
        P, obs, none = self.spec.pred, self.spec.obs, segmental.NONE
        out = {i: np.full((int(dm.seqs.offsets[i + 1] - dm.seqs.offsets[i]), P), none) for i in dm.trial_split.test}
        starts, decided, raw = [], [], []
        back = self.spec.past + obs - 1  # a window's start, from its last observed sample
        for batch in dm.test_dataloader():
            g = batch["g"] if current is None else pad([current[int(tr)] for tr in batch["trial"]], none)
            y = self.trial_outputs(batch, g.clamp(min=0))[-1]
            logp = self.logprobs(y, g.clamp(min=0))
            probs = self.decide(logp, g.clamp(min=0)).exp()
            labels = probs.argmax(-1).numpy()
            for j, (tr, n) in enumerate(zip(batch["trial"].tolist(), batch["length"].tolist())):
                known = np.convolve((g[j, :n] >= 0).numpy(), np.ones(obs), "full")[:n] == obs  # window all estimated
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
        batch = {"k": k, "mask": mask, "start": torch.zeros(len(k), dtype=torch.long)}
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
        g = torch.tensor(state["g"])
        logp, P, C = self.logprobs(y, g), self.spec.pred, self.n_classes
        lp = self.decide(logp, g)[0]
        out = {"future_gestures": lp.argmax(-1).numpy(), "probs": lp.exp().numpy()}
        if self.head != "duration":
            return out
        # what comes next however far off, and when, as forecast_scores reads the curve
        log_q = pred.next_logprobs(self.restrict(y[..., P: P + C]), g)[0].numpy()
        out["gesture_after"] = int((log_q + self.next_prior(state["g"])[0]).argmax())
        if state["kept"]:  # (an older checkpoint kept no training durations)
            stay = logp[0, :, state["g"][0]].exp().numpy()[None]
            rem = forecasts.time_to_change(stay, np.array(state["g"]), np.array([state["since"]]),
                                      np.array([state["pace"].ratio()]), state["kept"], pred.TIME_CAP_S * self.hz)[0]
            out["time_to_change_s"] = round(float(rem) / self.hz, 3)
        return out


class TrialTrajectory(TrialRegime, TrajectoryPrediction):
    """At every frame t, from the trial so far and the future gestures, the displacement over the next T_pred
    samples. `relative`: positions (in the kinematics too) as per-frame displacements. `correction_scale` (test
    time): the learnt correction to the guess (damped constant velocity) times s, 1 the model's own, 0 the guess:
    shrinking toward the baseline, s chosen on the validation trials (surgformer.evaluate ... --split val).
    `point` (K modes; a test-time option too): the point forecast is the most likely mode's path (`mode`) or the
    mixture's mean (`mean`, the modes weighted: the path of least expected squared error under the mixture).
    `hypotheses` (K modes; test time too): which K paths best-of-K scores and the stream gives
    (TrajectoryPrediction.best_of_k: K covering the mixture, or its K most likely modes)."""

    def trial_dims(self):
        P, C, K = self.spec.pred, self.n_classes, self.modes
        return self.n_feat + 6 + C + P * C, P * 6 if K == 1 else K * self.mode_width

    @property
    def mode_width(self) -> int:
        return self.spec.pred * 6 + 1 + self.spec.pred  # one mode's output: its path, weight and spread per step

    def split_modes(self, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """A K-mode output [..., K x mode_width] -> its paths [..., K*P*6], weight logits [..., K] and log spreads
        [..., K*P], flat as laid out; K read from the width (the model's K, or an ensemble's M x K)."""
        P = self.spec.pred
        K = y.shape[-1] // self.mode_width
        return y[..., :K * P * 6], y[..., K * P * 6:K * P * 6 + K], y[..., K * P * 6 + K:]

    def combine_members(self, outs):
        """One path each: the members' paths averaged. K modes each: the average of M mixtures is one mixture of
        their M x K modes, each weight divided by M (a deep ensemble's predictive distribution), laid out as one
        member's output with M x K modes."""
        if self.modes == 1:
            return mean_output(outs)
        parts = [self.split_modes(y) for y in outs]
        weights = [w.log_softmax(-1) - math.log(len(outs)) for _, w, _ in parts]
        return torch.cat([*(p[0] for p in parts), *weights, *(p[2] for p in parts)], -1)

    def make_metrics(self):
        return {}

    def read_modes(self, y: torch.Tensor, base: torch.Tensor):
        """The net's output [..., d_out] and the guess [..., T_pred, 6] -> paths [..., K, T_pred, 6] (normalised),
        log weights [..., K] and log spreads [..., K, T_pred] (None for one path: K = 1 is today's model)."""
        P, s = self.spec.pred, 1.0 if self.training else self.options.correction_scale
        if self.modes == 1:
            return (base + s * y.unflatten(-1, (P, 6)))[..., None, :, :], torch.zeros_like(y[..., :1]), None
        mu, logits, log_sigma = self.split_modes(y)
        K = logits.shape[-1]
        mu = s * mu.unflatten(-1, (K, P, 6))
        logw = logits.log_softmax(-1)
        log_sigma = log_sigma.unflatten(-1, (K, P)).clamp(-6.0, 3.0)
        return base[..., None, :, :] + mu, logw, log_sigma

    @staticmethod
    def most_likely(paths: torch.Tensor, logw: torch.Tensor) -> torch.Tensor:
        """[..., K, P, 6], [..., K] -> [..., P, 6]: the point forecast, the most likely mode's path."""
        idx = logw.argmax(-1)[..., None, None, None].expand(*paths.shape[:-3], 1, *paths.shape[-2:])
        return paths.gather(-3, idx)[..., 0, :, :]

    def point_path(self, paths: torch.Tensor, logw: torch.Tensor) -> torch.Tensor:
        """[..., K, P, 6], [..., K] -> [..., P, 6]: the point forecast `point` asks for (K = 1: the one path)."""
        if self.options.point == "mean":
            return (logw.exp()[..., None, None] * paths).sum(-3)
        return self.most_likely(paths, logw)

    def compute_metrics(self, stage):
        kept = getattr(self, f"{stage}_paths", [])
        if not kept:
            return {}
        pred, true = (torch.cat([k[i] for k in kept]) for i in (0, 1))
        return trajectory_errors(pred, true, f"{stage}/")

    def trial_inputs(self, batch, g_fut=None) -> torch.Tensor:
        """[B,T,d_in]: kinematics (positions as per-frame displacements when relative), tooltip positions (the
        same), the current gesture and the next T_pred gestures (ground truth unless g_fut [B,T,T_pred])."""
        k, p, g = batch["k"], batch["p"], batch["g"]
        if self.relative:
            k = k.clone()
            k[..., self.pos_feats] = diff(k[..., self.pos_feats]) * self.hz
            p = diff(p) * self.hz
        g_fut = futures(g, self.spec.pred) if g_fut is None else g_fut
        return torch.cat([k, p, self.onehot(g), self.onehot(g_fut).flatten(2)], -1)

    def trial_modes(self, batch, g_fut=None) -> list[tuple]:
        """Every stage's (paths [B,T,K,T_pred,6] normalised, log weights [B,T,K], log spreads or None)."""
        p = batch["p"]
        before = torch.cat([p[:, :1], p[:, :-1]], 1)
        base = p[:, :, None] + self.guess(p, before)
        return [self.read_modes(y, base) for y in self.net(self.trial_inputs(batch, g_fut), batch["mask"])]

    def trial_paths(self, batch, g_fut=None) -> list[torch.Tensor]:
        """Predicted positions [B,T,T_pred,6] (normalised) of every stage: the point forecast."""
        return [self.point_path(paths, logw) for paths, logw, _ in self.trial_modes(batch, g_fut)]

    def loss(self, batch, modes=None):
        """One path: L2 summed over T_pred (the paper's). K modes: the negative log-likelihood of the true path
        under the mixture (isotropic Gaussians per step, in normalised units)."""
        modes = modes if modes is not None else self.trial_modes(batch)
        target = futures(batch["p"], self.spec.pred)
        T = batch["p"].shape[1]
        ok = torch.arange(T, device=target.device)[None] + self.spec.pred < batch["length"][:, None]
        total = 0.0
        for paths, logw, log_sigma in modes:
            if log_sigma is None:
                total = total + ((paths[..., 0, :, :] - target) ** 2).sum((2, 3))[ok].mean()
                continue
            d2 = ((paths - target[..., None, :, :]) ** 2).sum(-1)  # [B,T,K,P]
            log_n = (-0.5 * d2 * torch.exp(-2 * log_sigma) - 6 * log_sigma).sum(-1)  # constants dropped
            total = total - torch.logsumexp(logw + log_n, -1)[ok].mean()
        return total

    def on_validation_epoch_start(self):
        self.val_paths = []

    def on_test_epoch_start(self):
        super().on_test_epoch_start()
        self.test_paths = []

    def evaluate(self, batch, stage, batch_idx):
        modes = self.trial_modes(batch)
        paths_k, logw, log_sigma = modes[-1]
        point = self.point_path(paths_k, logw)
        target = futures(batch["p"], self.spec.pred)
        kept = self.val_paths if stage == "val" else self.test_paths
        for j, n in enumerate(batch["length"].tolist()):
            t = self.trial_windows(n)
            kept.append((self.to_mm(point[j, t]).detach().cpu(), self.to_mm(target[j, t]).cpu()))
        if stage == "test":
            g_last = futures(batch["g"], self.spec.pred)[..., -1]
            extra = {} if log_sigma is None else {  # the mixture at the horizon, in mm (spread per axis)
                "modes": self.to_mm(paths_k), "logw": logw,
                "sigma": torch.exp(log_sigma[..., -1:]) * self.pos_std}
            self.keep_trials(stage, batch, path=self.to_mm(point), true=self.to_mm(target), gesture=g_last,
                             held=self.to_mm(batch["p"]), **extra)
        return self.loss(batch, modes)

    def window_outputs(self) -> dict[str, np.ndarray]:
        rows = {"trial": [], "t": [], "pred": [], "true": [], "gesture": [], "held": [], "true_path": []}
        for i, v in sorted(self.test_outputs().items()):
            t = self.trial_windows(len(v["path"]))
            rows["trial"].append(np.full(len(t), i))
            rows["t"].append(t - self.spec.obs + 1)  # the window's first observed sample
            rows["pred"].append(v["path"][t, -1])
            rows["true"].append(v["true"][t, -1])
            rows["gesture"].append(v["gesture"][t])
            rows["held"].append(v["held"][t])
            rows["true_path"].append(v["true"][t])
            for k in ("modes", "logw", "sigma"):
                if k in v:
                    rows.setdefault(k, []).append(v[k][t])
        return {k: np.concatenate(v) for k, v in rows.items()}

    @torch.no_grad()
    def paths(self, dm, current: dict[int, np.ndarray] | None = None,
              future: dict[int, np.ndarray] | None = None) -> tuple[dict[int, np.ndarray], dict[int, tuple]]:
        """TrajectoryPrediction.paths, from this regime's batches."""
        obs, out, mixtures = self.spec.obs, self.no_paths(dm), {}
        for batch in dm.test_dataloader():
            g, g_fut = batch["g"], None
            if current is not None:
                g = pad([current[int(tr)] for tr in batch["trial"]], segmental.NONE)
                g_fut = torch.nn.utils.rnn.pad_sequence([torch.from_numpy(future[int(tr)]) for tr in batch["trial"]],
                                                        batch_first=True, padding_value=segmental.NONE)
            paths_k, logw, log_sigma = self.trial_modes(dict(batch, g=g.clamp(min=0)), None if g_fut is None else
                                                        g_fut.clamp(min=0))[-1]
            mm = self.to_mm(self.point_path(paths_k, logw)).numpy()
            for j, (tr, n) in enumerate(zip(batch["trial"].tolist(), batch["length"].tolist())):
                t = self.trial_windows(n)
                if g_fut is not None:
                    known = np.convolve((g[j, :n] >= 0).numpy(), np.ones(obs), "full")[:n] == obs
                    t = t[known[t] & (g_fut[j, t] >= 0).all(-1).numpy()]
                out[tr][t] = mm[j, t]
                if log_sigma is not None:
                    mixtures[tr] = t, (self.to_mm(paths_k[j, t]).numpy(), logw[j, t].numpy(),
                                       (torch.exp(log_sigma[j, t][..., -1:]) * self.pos_std).numpy())
        return out, mixtures

    def export_inputs(self, batch=2):
        s, c = self.spec, self.n_classes
        return (torch.randn(batch, s.obs, self.n_feat), torch.randint(0, c, (batch, s.obs)),
                torch.randn(batch, s.obs, 6), torch.ones(batch, s.obs, dtype=torch.bool))

    def export_forward(self, k, g, p, mask):
        """(k, g [B,T], p [B,T,6], mask [B,T]) -> [B,T,T_pred,6] mm, each frame's forecast (the future gestures
        taken from g)."""
        return self.to_mm(self.trial_paths({"k": k, "g": g, "p": p, "mask": mask})[-1])

    def stream_frame_input(self, state, k, p, gesture=None, future=None):
        fut = torch.as_tensor(np.asarray(future, dtype=np.int64))
        if fut.shape != (self.spec.pred,):
            raise ValueError(f"traj_pred needs {self.spec.pred} future gestures, got {tuple(fut.shape)}")
        prev_k, prev_p = state.get("k", k), state.get("p", p)
        state["k"], state["p"], state["before"] = k, p, prev_p
        if self.relative:
            k = k.clone()
            k[self.pos_feats] = (k[self.pos_feats] - prev_k[self.pos_feats]) * self.hz
            dp = (p - prev_p) * self.hz
        else:
            dp = p
        return torch.cat([k, dp, self.eye[int(gesture)], self.eye[fut].flatten()])[None]

    def stream_output(self, y, state):
        """The point forecast in mm (`point`); with K modes also every mode's path, weight and spread per step and axis
        (mm, one standard deviation of its isotropic Gaussian in normalised units), and with `hypotheses=cover` the K
        paths that cover the mixture and their weights."""
        p = state["p"]
        paths, logw, log_sigma = self.read_modes(y[0], p + self.guess(p, state["before"]))
        out = {"future_positions_mm": self.to_mm(self.point_path(paths, logw)).numpy()}
        if log_sigma is not None:
            out |= {"modes_mm": self.to_mm(paths).numpy(), "mode_weights": logw.exp().numpy(),
                    "mode_sigma_mm": (torch.exp(log_sigma)[..., None] * self.pos_std).numpy()}
            if self.options.hypotheses == "cover":  # the K paths best-of-K scores, as the test chose them
                h, hw = self.best_of_k(out["modes_mm"][None], logw.numpy()[None], out["mode_sigma_mm"][None, :, -1])
                out |= {"hypotheses_mm": h[0], "hypothesis_weights": np.exp(hw[0])}
        return out


MODULES = {c.NAME: c for c in (TrialRecognition, TrialPrediction, TrialTrajectory)}
