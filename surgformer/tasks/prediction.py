"""Gesture prediction: the next T_pred samples of gestures, from the kinematics and the current gestures."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torchmetrics import MeanMetric

from surgformer import segmental
from surgformer.models import ConfigError, is_whole_trial
from surgformer.tasks.base import ce_sum
from surgformer.tasks.gestures import GestureTask

HEADS = ("auto", "classifier", "duration")  # auto: duration for whole-trial models, else classifier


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
    """Window models: K[t+1..t+T_obs] and current G[t+1..t+T_obs] -> future G[t+T_obs+1..t+T_obs+T_pred], one
    pass (the paper). Whole-trial models (causal): at every frame t, from the kinematics and the gestures of
    the trial so far (with how long the current one has lasted, the one before it and the trial's progress),
    G[t+1..t+T_pred]; `task.options.head=duration` predicts instead, for each future step, the chance that the
    current gesture has ended and which gesture comes next. The current gestures are ground truth here (the
    paper's row); the cascade feeds the recogniser's estimates."""

    NAME = "gesture_pred"
    STREAM_INPUTS = ("gesture",)

    def __init__(self, hold_prior: bool = False, head: str = "classifier", switch_margin: float = 0.0, **kw):
        if head not in HEADS:
            raise ConfigError(f"task.options.head must be one of {HEADS}, got {head!r}")
        if not 0.0 <= switch_margin < 1.0:
            raise ConfigError(f"task.options.switch_margin must be in [0, 1), got {switch_margin}")
        if head == "auto":  # the duration head needs the trial so far: window models have the classifier only
            head = "duration" if is_whole_trial(kw.get("model") or {}) else "classifier"
        self.head, self.switch_margin = head, float(switch_margin)
        super().__init__(hold_prior=hold_prior, head=head, switch_margin=switch_margin, **kw)
        if head == "duration" and not self.whole_trial:
            raise ConfigError("task.options.head=duration needs a whole-trial model (model=mstcn, ...)")
        # not in the paper: a learned bonus on the last observed gesture's logit, so the model starts from
        # "the current gesture goes on" (a strong baseline 1 s ahead) and learns when it ends
        self.hold = nn.Parameter(torch.tensor(4.0)) if hold_prior else None
        self.FIRST_OUTPUT = self.spec.obs

    def dims(self):
        return self.n_feat, self.n_classes, self.n_classes

    def trial_dims(self):
        P, C = self.spec.pred, self.n_classes
        return self.n_feat + 2 * C + 2, (P + C if self.head == "duration" else P * C)

    def headline(self):
        return ["test/acc", "baseline/previous_gesture/acc", "baseline/grammar/acc", "baseline/majority/acc",
                *self.segmental_headline()]

    # -- window models
    def forward_batch(self, batch):
        logits = self.net(batch["k"], self.onehot(batch["g_obs"]))
        if self.hold is not None:
            logits = logits + self.hold * self.onehot(batch["g_obs"][:, -1:])
        return logits

    def loss(self, batch):
        if self.whole_trial:
            return self.trial_loss(batch)
        return ce_sum(self.forward_batch(batch), batch["g_fut"])

    def evaluate(self, batch, stage, batch_idx):
        if self.whole_trial:
            return self.trial_evaluate(batch, stage)
        logits, y = self.forward_batch(batch), batch["g_fut"]
        self.metrics[stage]["acc"].update(logits.argmax(-1).flatten(), y.flatten())
        self.keep(stage, batch, pred=logits.argmax(-1)[:, -1], true=y[:, -1], probs=logits.softmax(-1))
        return ce_sum(logits, y)

    # -- whole-trial models
    def make_metrics(self):
        if self.whole_trial:
            return {"acc": MeanMetric()}
        return super().make_metrics()

    def trial_logprobs(self, batch, g: torch.Tensor | None = None) -> list[torch.Tensor]:
        """log-probabilities [B,T,T_pred,C] of every stage, from current gestures g (default: the batch's)."""
        g = batch["g"] if g is None else g
        x = torch.cat([batch["k"], gesture_context(g, batch["start"], self.hz, self.n_classes)], -1)
        return [self.logprobs(y, g) for y in self.net(x, batch["mask"])]

    def logprobs(self, y: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        P = self.spec.pred
        if self.head == "duration":  # hold_prior: a learned offset that makes "the gesture goes on" the start
            return mixture_logprobs(y if self.hold is None else torch.cat([y[..., :P] - self.hold, y[..., P:]], -1),
                                    g, P)
        logits = y.unflatten(-1, (P, self.n_classes))
        if self.hold is not None:
            logits = logits + self.hold * self.onehot(g)[..., None, :]
        return logits.log_softmax(-1)

    def scored(self, batch) -> torch.Tensor:
        """[B,T]: the frames whose whole future lies in the trial (trained on; scored where a window ends)."""
        T = batch["g"].shape[1]
        return torch.arange(T, device=batch["g"].device)[None] + self.spec.pred < batch["length"][:, None]

    def trial_loss(self, batch, logps=None):
        logps = logps if logps is not None else self.trial_logprobs(batch)
        target, ok = futures(batch["g"], self.spec.pred), self.scored(batch)
        return sum(-lp.gather(-1, target[..., None])[..., 0].sum(-1)[ok].mean() for lp in logps)

    @property
    def TEST_TIME(self) -> dict:  # noqa: N802 - options that act only when deciding (surgformer.evaluate)
        return {"switch_margin": float} if self.whole_trial else {}

    def set_test_option(self, key: str, value: str) -> None:
        self.switch_margin = self.TEST_TIME[key](value)
        self.hparams[key] = self.switch_margin

    def decide(self, logp: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """The forecast distribution [..., T_pred, C] that labels are read from: with task.options.switch_margin
        m, the current gesture's probability is raised by m (then renormalised), so a change is predicted only
        where the model is that much surer of it than of the gesture going on (chosen on validation trials)."""
        if not self.switch_margin:
            return logp
        p = logp.exp() + self.switch_margin * self.onehot(g)[..., None, :]
        return (p / p.sum(-1, keepdim=True)).log()

    def trial_evaluate(self, batch, stage):
        logps = self.trial_logprobs(batch)
        decided = self.decide(logps[-1], batch["g"])
        labels, target = decided.argmax(-1), futures(batch["g"], self.spec.pred)
        for j, n in enumerate(batch["length"].tolist()):
            t = self.trial_windows(n)
            if len(t):
                self.metrics[stage]["acc"].update((labels[j, t] == target[j, t]).float().mean(), len(t))
        self.keep_trials(stage, batch, probs=decided.exp())
        return self.trial_loss(batch, logps)

    def trial_labels(self, dm):
        if not self.whole_trial:
            return self.window_trial_labels(dm)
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

    def timeline_title(self) -> str:
        return (f"prediction {self.spec.pred / self.hz:g} s ahead, online (latest forecast of each frame) and "
                "offline (forecasts averaged)")

    # -- the cascade
    @torch.no_grad()
    def forecast(self, dm, current: dict[int, np.ndarray] | None = None) -> dict[int, np.ndarray]:
        """Each test trial's forecast [n, T_pred] at every sample that ends a window (its last observed one;
        segmental.NONE elsewhere), fed the ground-truth current gestures (current=None) or `current` (per trial,
        labels at this model's rate): a window whose observed samples lack an estimate (NONE) gets none."""
        P, obs, none = self.spec.pred, self.spec.obs, segmental.NONE
        out = {i: np.full((int(dm.seqs.offsets[i + 1] - dm.seqs.offsets[i]), P), none) for i in dm.trial_split.test}
        for batch in dm.test_dataloader():
            if not self.whole_trial:
                rows = zip(batch["trial"].tolist(), batch["t"].tolist())
                g = batch["g_obs"] if current is None else torch.stack([
                    torch.from_numpy(current[tr][t: t + obs]) for tr, t in rows])
                labels = self.forward_batch(dict(batch, g_obs=g.clamp(min=0))).argmax(-1).numpy()
                for j, (tr, t) in enumerate(zip(batch["trial"].tolist(), batch["t"].tolist())):
                    if (g[j] >= 0).all():
                        out[tr][t + obs - 1] = labels[j]
                continue
            g = batch["g"] if current is None else pad([current[int(tr)] for tr in batch["trial"]], none)
            labels = self.decide(self.trial_logprobs(batch, g.clamp(min=0))[-1], g.clamp(min=0)).argmax(-1).numpy()
            for j, (tr, n) in enumerate(zip(batch["trial"].tolist(), batch["length"].tolist())):
                known = np.convolve((g[j, :n] >= 0).numpy(), np.ones(obs), "full")[:n] == obs  # window all estimated
                t = self.trial_windows(n)
                t = t[known[t]]
                out[tr][t] = labels[j, t]
        return out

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

    # -- export and streaming
    def export_inputs(self, batch=2):
        k = torch.randn(batch, self.spec.obs, self.n_feat)
        g = torch.randint(0, self.n_classes, (batch, self.spec.obs))
        if self.whole_trial:
            return k, g, torch.ones(batch, self.spec.obs, dtype=torch.bool)
        return k, g

    def export_forward(self, k, g, mask=None):
        """Window models: (k [B,T,F], g_obs [B,T]) -> logits [B,T_pred,16]. Whole-trial models: (k, g [B,T],
        mask [B,T]) -> log-probabilities [B,T,T_pred,16] of the frames each row's forecast covers."""
        if self.whole_trial:
            batch = {"k": k, "mask": mask, "start": torch.zeros(len(k), dtype=torch.long)}
            return self.trial_logprobs(batch, g)[-1]
        return self.forward_batch({"k": k, "g_obs": g})

    def stream_window(self, net, k, context):
        logits = net(k, context["g"])[0]
        return {"future_gestures": logits.argmax(-1).numpy(), "probs": logits.softmax(-1).numpy()}

    def stream_frame_input(self, state, k, p, gesture=None, future=None):
        if "context" not in state:
            state["context"] = ContextState(self.hz, self.n_classes)
            state["g"] = []
        state["g"] = [int(gesture)]
        return torch.cat([k, state["context"].step(int(gesture))])[None]

    def stream_output(self, y, state):
        g = torch.tensor(state["g"])
        lp = self.decide(self.logprobs(y, g), g)[0]
        return {"future_gestures": lp.argmax(-1).numpy(), "probs": lp.exp().numpy()}

    def describe(self, out: dict) -> str:
        return "next: " + " ".join(f"G{g}" for g in out["future_gestures"])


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
