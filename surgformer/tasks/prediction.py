"""Gesture prediction: the next T_pred samples of gestures, from the kinematics and the current gestures.

The task's own: the duration-aware output, hold prior, switch margin, grammar, baselines and forecast metrics;
the gesture context is in surgformer/tasks/context.py, how each regime reads, decodes and streams in regimes/."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from surgformer import forecasts, plots
from surgformer.tasks.gestures import GestureTask
from surgformer.tasks.options import Options, option

HEADS = ("auto", "classifier", "duration")  # auto: the regime's (duration for whole-trial models)
TIME_CAP_S = 10  # time to change is scored up to this many seconds (a longer gesture counts as 10 s)
KEPT_DURATIONS = 512  # training segments' durations kept per gesture in the checkpoint (more: as many quantiles)
HAZARD_SAMPLES = 512  # the duration prior's hazard per gesture up to this many samples (longer: the last one's)


def futures(x: torch.Tensor, steps: int) -> torch.Tensor:
    """[B,T,...] -> [B,T,steps,...]: row t holds x[t+1..t+steps] (zeros past the end)."""
    pad = torch.zeros_like(x[:, :steps])
    x = torch.cat([x, pad], 1)
    return torch.stack([x[:, j + 1: j + 1 + x.shape[1] - steps] for j in range(steps)], 2)


def next_logprobs(logits: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
    """The duration head's next-gesture logits [..., C] -> log q(c): the next gesture differs from the current."""
    return logits.masked_fill(F.one_hot(current, logits.shape[-1]).bool(), float("-inf")).log_softmax(-1)


def mixture_logprobs(out: torch.Tensor, current: torch.Tensor, steps: int, temperature: float = 1.0) -> torch.Tensor:
    """The duration-aware head: out [...,steps + C] = per-step logits that the current gesture ends at that step
    (a hazard) and the logits of the gesture that comes next. log P(g_{t+j} = c) for c = current is log S_j (the
    chance it has not ended by step j); for any other c it is log(1 - S_j) + log q(c). -> [..., steps, C].
    `temperature` T divides the logit of 1 - S_j, the chance of a change by step j (T > 1 flattens it)."""
    log_survive = F.logsigmoid(-out[..., :steps]).cumsum(-1)  # [..., steps]
    log_ended = torch.log((-torch.expm1(log_survive)).clamp(min=1e-12))
    if temperature != 1:  # still a survival curve: dividing by T > 0 keeps the logits' order over j
        logit = (log_ended - log_survive) / temperature
        log_survive, log_ended = F.logsigmoid(-logit), F.logsigmoid(logit)
    cur = F.one_hot(current, out.shape[-1] - steps).bool()
    log_q = next_logprobs(out[..., steps:], current)
    mix = log_ended[..., None] + log_q[..., None, :]
    return torch.where(cur[..., None, :], log_survive[..., None].expand_as(mix), mix)


@dataclass(frozen=True)
class PredictionOptions(Options):
    TASK = "gesture_pred"

    baseline_prior: bool = option(True, "duration head: start from the training users' statistics: the log-"
                                  "frequency of each gesture after the current one is added to the next-gesture "
                                  "logits, the logit of their duration hazard to the change logits; untrained, "
                                  "the model forecasts as the survival baseline and the grammar")
    hold_prior: bool = option(True, "start from \"the current gesture goes on\": a learnt bonus on its logit "
                              "(classifier) or a learnt offset against the chance it ends (duration head)")
    head: str = option("auto", "duration (per future step the chance the current gesture has ended, and which "
                       "gesture comes next; whole-trial models) | classifier (each future step's gesture) | auto: "
                       "duration for whole-trial models, classifier for window models", choices=HEADS)
    switch_margin: float = option(0.0, "whole-trial models: predict a change only where its probability beats the "
                                  "current gesture's by this much (0: argmax)", lo=0.0, below=1.0, test_time=True)
    change_temperature: float = option(1.0, "duration head: the logit of the chance of a change by each step is "
                                       "divided by this (1: as trained; > 1 softens it)", above=0.0, test_time=True)
    next_weight: float = option(1.0, "duration head: weight of also learning, at every frame, which gesture comes "
                                "next however far off (0: only from changes inside the horizon)", lo=0.0)
    pace_prior_s: float = option(16.0, "time to change past the horizon and the pace baseline: the training users' "
                                 "durations stretched by the surgeon's pace so far, with this many seconds of "
                                 "prior at pace 1 (inf: no stretch)", lo=0.0, inf=True, test_time=True)
    grammar_weight: float = option(0.0, "the next gesture from the model's chances times the training users' "
                                   "transition frequencies to this power (0: the model's alone, which with "
                                   "baseline_prior starts from them)", lo=0.0, test_time=True)
    correction_scale: float = option(1.0, "baseline_prior, test time: what the head learnt on top of the training "
                                     "users' hazard and transitions times this (1: the model's own, 0: the "
                                     "baselines' alone)", lo=0.0, hi=1.0, test_time=True)
    calibrate: bool = option(True, "after training, choose the test-time options on the run's validation trials "
                             "(surgformer/calibrate.py); false: keep the values set here")


class GesturePrediction(GestureTask):
    """K[t+1..t+T_obs] and the current gestures -> the gestures of the next T_pred samples; its options are
    PredictionOptions (the test-time ones chosen per run on its validation trials: CALIBRATE). The current
    gestures are ground truth here (the paper's row); the cascade feeds the recogniser's estimates."""

    NAME = "gesture_pred"
    OPTIONS = PredictionOptions
    HEAD = "classifier"  # what head=auto builds (the whole-trial regime's: duration)
    STREAM_INPUTS = ("gesture",)
    REFIT_STATE = GestureTask.REFIT_STATE + ("durations", "transitions", "hazard_logit")
    RIVALS = {"test/acc": ("previous_gesture", "grammar"), "test/change/acc": ("previous_gesture", "grammar"),
              "test/next/acc": ("grammar",), "test/time_to_change/mae_s": ("survival", "survival_median", "pace"),
              "test/change_prob/ece": ("survival",)}
    # calibrate.py: (option, values tried, the validation metric that chooses), in this order
    CALIBRATE = (("correction_scale", (0.0, 0.25, 0.5, 0.75, 1.0), "nll"),
                 ("change_temperature", (0.5, 0.75, 1.0, 1.5, 2.0, 3.0), "change_prob/nll"),
                 ("switch_margin", (0.0, 0.2, 0.4, 0.6, 0.8, 0.9), "acc"),
                 ("grammar_weight", (0.0, 0.5, 1.0, 2.0, 3.0), "next/acc"),
                 ("pace_prior_s", (4.0, 16.0, 64.0, float("inf")), "time_to_change/mae_s"))

    @classmethod
    def resolve(cls, options, ensemble):
        head = cls.HEAD if options.head == "auto" else options.head
        if head != "duration":  # both train or start the duration head: a classifier has neither
            options = dataclasses.replace(options, next_weight=0.0, baseline_prior=False)
        return dataclasses.replace(options, head=head)  # what was built, not what was asked

    @property
    def head(self) -> str:
        return self.options.head

    def init_task(self):
        super().init_task()
        # not in the paper: a learned bonus on the last observed gesture's logit, so the model starts from
        # "the current gesture goes on" (a strong baseline 1 s ahead) and learns when it ends
        # (with the duration prior the offset starts at 0: the prior is already "the gesture goes on" as long as
        # the training users' gestures went on)
        self.hold = nn.Parameter(torch.tensor(0.0 if self.options.baseline_prior else 4.0)) if self.options.hold_prior \
            else None
        # the training users' segment durations per gesture (samples, NaN-padded): the stream's time to change
        self.register_buffer("durations", torch.full((self.n_classes, KEPT_DURATIONS), float("nan")))
        # how often each gesture followed each one on the training users: the grammar_weight prior on what next
        self.register_buffer("transitions", torch.zeros(self.n_classes, self.n_classes))
        # baseline_prior: the logit of the training users' duration hazard per gesture and samples lasted
        self.register_buffer("hazard_logit", torch.zeros(self.n_classes, HAZARD_SAMPLES))

    def fit_to(self, dm):
        super().fit_to(dm)
        follow, durations = self.training_segments(dm)
        self.transitions.copy_(torch.from_numpy(follow))
        self.durations.fill_(float("nan"))
        for g, d in durations.items():
            if len(d) > KEPT_DURATIONS:
                d = np.quantile(d, (np.arange(KEPT_DURATIONS) + 0.5) / KEPT_DURATIONS)
            self.durations[g, : len(d)] = torch.from_numpy(np.sort(d).astype(np.float32))
        h = forecasts.hazards(durations, self.n_classes, HAZARD_SAMPLES)
        self.hazard_logit.copy_(torch.from_numpy(np.log(h / (1 - h))))

    def prior_logits(self, g: torch.Tensor, since: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """baseline_prior: gestures g [...] that have lasted `since` samples before -> the training users' hazard
        logits of the next T_pred steps [..., T_pred] and next-gesture log-frequencies [..., C] (+0.5 counts)."""
        x = (since[..., None] + torch.arange(1, self.spec.pred + 1, device=g.device)).clamp(max=HAZARD_SAMPLES - 1)
        counts = self.transitions[g] + 0.5
        return self.hazard_logit[g[..., None], x], (counts / counts.sum(-1, keepdim=True)).log()

    def next_prior(self, current: np.ndarray) -> np.ndarray:
        """[N] current gestures -> [N, C] w log P(next = c | current) by the training users' transitions (half a
        count added to each), w = grammar_weight: added to the model's log-chance of each next gesture."""
        counts = self.transitions.cpu().double().numpy()[current] + 0.5
        return self.options.grammar_weight * np.log(counts / counts.sum(1, keepdims=True))

    def kept_durations(self) -> dict[int, np.ndarray]:
        """fit_to's durations per gesture the training users performed (empty for an older checkpoint)."""
        rows = self.durations.cpu().numpy()
        return {g: r[~np.isnan(r)] for g, r in enumerate(rows) if not np.isnan(r).all()}

    def headline(self):
        return ["test/acc", "baseline/previous_gesture/acc", "baseline/grammar/acc", "baseline/majority/acc",
                "test/change/acc", "baseline/previous_gesture/change/acc", "baseline/grammar/change/acc",
                "test/next/acc", "baseline/grammar/next/acc", "test/time_to_change/mae_s",
                *(f"baseline/{b}/time_to_change/mae_s" for b in ("survival", "survival_median", "pace")),
                "test/change_prob/ece", "baseline/survival/change_prob/ece", *self.segmental_headline()]

    def timeline_title(self) -> str:
        return (f"prediction {self.spec.pred / self.hz:g} s ahead, online (latest forecast of each frame) and "
                "offline (forecasts averaged)")

    def describe(self, out: dict) -> str:
        return "next: " + " ".join(self.class_names[g] for g in out["future_gestures"])

    # -- baselines
    def training_segments(self, dm) -> tuple[np.ndarray, dict[int, np.ndarray]]:
        """From the training trials' transcriptions: how often each gesture followed each one [C, C], and every
        segment's duration in samples, by gesture."""
        covered = dm.split_frames("train")  # cv=holdout has no training trials: the trials its windows touch
        train = dm.trial_split.train if dm.trial_split is not None else np.unique(dm.seqs.trial_of(np.flatnonzero(
            covered)))
        return forecasts.transcriptions(dm.seqs.labels, dm.seqs.offsets, train, self.n_classes)

    def view(self, dm, labels: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What a forecast at samples t is fed, from these labels (the truth, or a recogniser's estimates) up to
        t: the current gesture, the samples it has lasted, and the surgeon's pace so far (forecasts.pace)."""
        mean = forecasts.mean_durations(self.training_segments(dm)[1], self.n_classes)
        r = forecasts.pace(labels, dm.seqs.offsets, mean, self.options.pace_prior_s * self.hz)
        return labels[t], forecasts.segments_of(labels, dm.seqs.offsets)[0][t], r[t]

    def test_windows(self, dm, starts: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Each test window's (or these windows') last observed sample, its current gesture, its T_pred future
        labels, and what the forecast metrics score: how long the current gesture has lasted, how long it still
        lasts and the gesture after it (NONE where the trial ends first), and the surgeon's pace so far."""
        s = dm.spec
        t = s.last_observed(dm.split.test if starts is None else starts)
        _, remaining, nxt = forecasts.segments_of(dm.seqs.labels, dm.seqs.offsets)
        cur, elapsed, pace = self.view(dm, dm.seqs.labels, t)
        return {"t": t, "current": cur, "target": dm.seqs.labels[t[:, None] + 1 + np.arange(s.pred)],
                "elapsed": elapsed, "remaining": remaining[t], "next": nxt[t], "pace": pace}

    def baselines(self, dm):
        """On the test windows: majority class; the current gesture held (previous_gesture); the transcription
        grammar: the current gesture until its mean duration on the training users has passed, then the most
        frequent gesture after it; the survival baseline: the training users' mean remaining duration of the
        gesture given the time already spent in it, and the share of those segments that end within the
        horizon (its chance of a change); survival_median: its median instead; the pace baseline: that median
        with the training durations stretched to the surgeon's pace so far. Forecast metrics for each."""
        w = self.test_windows(dm)
        out = {"baseline/majority/acc": float((w["target"] == self.majority(dm)).mean())}
        return out | self.baseline_forecasts(dm, w, (w["current"], w["elapsed"], w["pace"]))

    def baseline_forecasts(self, dm, w: dict, view: tuple) -> dict[str, float]:
        """The baselines of windows `w` given what they are fed, `view` (current gesture, samples it has lasted,
        pace: the truth, or from a recogniser's estimates in the cascade); scored against the truth."""
        (cur, since, pace), target, P = view, w["target"], dm.spec.pred
        last = cur[:, None]
        follow, durations = self.training_segments(dm)  # read once for the grammar and the survival baseline
        nxt = forecasts.successors(follow)  # the grammar: the most frequent gesture after each one
        mean_dur = forecasts.mean_durations(durations, self.n_classes)
        # frame t+j would be the gesture's (since + 1 + j)-th sample
        grammar = np.where(since[:, None] + 1 + np.arange(1, P + 1) > mean_dur[last], nxt[last], last)
        out = {"baseline/previous_gesture/acc": float((last == target).mean()),
               "baseline/grammar/acc": float((grammar == target).mean())}
        held = np.broadcast_to(last, target.shape)
        for name, pred in (("previous_gesture", held), ("grammar", grammar)):
            out[f"baseline/{name}/change/acc"], _ = forecasts.change_accuracy(pred, target, w["current"])
        has_next = w["next"] != forecasts.NONE
        out["baseline/grammar/next/acc"] = float((nxt[cur] == w["next"])[has_next].mean())
        cap = TIME_CAP_S * self.hz
        rem, p_change = forecasts.survival_baseline(durations, cur, since, cap, P)
        out["baseline/survival/time_to_change/mae_s"] = float(
            np.abs(rem - np.minimum(w["remaining"], cap)).mean() / self.hz)
        out["baseline/survival/change_prob/ece"] = forecasts.ece(p_change, w["remaining"] <= P)[0]
        for name, stretch in (("survival_median", None), ("pace", pace)):  # the medians: least absolute error
            rem = forecasts.survival_baseline(durations, cur, since, cap, P, stretch, 0.5)[0]
            out[f"baseline/{name}/time_to_change/mae_s"] = float(
                np.abs(rem - np.minimum(w["remaining"], cap)).mean() / self.hz)
        return out

    def forecast_metrics(self, dm) -> tuple[dict, object]:
        """The model's forecast metrics on the test windows (beside the baselines'), and its reliability diagram."""
        starts, *forecast = self.window_probs(dm)
        out, points = self.forecast_scores(dm, self.test_windows(dm, starts), *forecast)
        P = dm.spec.pred
        return out, plots.reliability(points, f"chance of a change within {P / self.hz:g} s "
                                              f"(ECE {out['test/change_prob/ece']:.3f})")

    def forecast_scores(self, dm, w: dict, decided, raw, view: tuple | None = None) -> tuple[dict, list]:
        """Forecast metrics of windows `w` (test_windows) from their forecast distributions [N, T_pred, C]
        (`decided`: what labels are read from; `raw`: the model's own), and the reliability diagram's points.
        `view` (current gestures, samples each has lasted, pace) is what the model was fed: the truth by default,
        a recogniser's estimates in the cascade; the targets are the truth (window_scores)."""
        s = self.window_scores(dm, w, decided, raw, view)
        out = {f"test/{k}": float(np.nanmean(v)) if np.isfinite(v).any() else float("nan") for k, v in s.items()
               if k in ("change/acc", "next/acc", "time_to_change/mae_s")}
        out["test/change/windows"] = int(np.isfinite(s["change/acc"]).sum())
        out["test/change_prob/ece"], points = forecasts.ece(s["p_change"], w["remaining"] <= dm.spec.pred)
        return out, points

    def tested_windows(self, dm) -> tuple[dict[str, np.ndarray], np.ndarray]:
        starts, decided, raw = self.window_probs(dm)  # (window_scores of the last test loop's windows)
        w = self.test_windows(dm, starts)
        return self.window_scores(dm, w, decided, raw), w["t"]

    def window_scores(self, dm, w: dict, decided, raw, view: tuple | None = None) -> dict[str, np.ndarray]:
        """Each window's scores [N] (NaN where a metric does not score it): all steps' accuracy, the change
        windows' (those whose gesture changes in the horizon), the next gesture's (a next gesture in the trial),
        the chance of a change within the horizon (p_change) and its log loss, and time to change (duration head:
        it needs a survival curve; a classifier head's per-step marginals may leave and return to the current
        gesture, so its chance of a change is the largest per-step chance of another gesture, a lower bound)."""
        P = dm.spec.pred
        cur, since, pace = (w["current"], w["elapsed"], w["pace"]) if view is None else view
        hit = (decided.argmax(-1) == w["target"]).mean(1)
        nxt = forecasts.next_from_probs(raw, cur, self.next_prior(cur))
        stay = raw[np.arange(len(cur)), :, cur]  # [N, P] P(g_{t+j} = current)
        p_change = 1 - stay[:, -1] if self.head == "duration" else (1 - stay).max(1)
        changed, q = w["remaining"] <= P, np.clip(p_change, 1e-6, 1 - 1e-6)
        true_p = np.take_along_axis(raw, w["target"][..., None], -1)[..., 0]  # [N, P]: the truth's chance
        changes = forecasts.change_mask(w["target"], w["current"])
        out = {"acc": hit, "nll": -np.log(true_p.clip(1e-9, 1)).sum(1), "change/acc": np.where(changes, hit, np.nan),
               "next/acc": np.where(w["next"] != forecasts.NONE, nxt == w["next"], np.nan), "p_change": p_change,
               "change_prob/nll": -np.where(changed, np.log(q), np.log(1 - q))}
        if self.head == "duration":  # S_j: the chance it has not ended by step j
            cap = TIME_CAP_S * self.hz  # the model sees only T_pred: past it, the stretched training durations
            rem = forecasts.time_to_change(stay, cur, since, pace, self.training_segments(dm)[1], cap)
            out["time_to_change/mae_s"] = np.abs(rem - np.minimum(w["remaining"], cap)) / self.hz
        return out

    def analyse(self, dm, out):
        metrics, figures = super().analyse(dm, out)
        more, fig = self.forecast_metrics(dm)
        figures["test/change_reliability"] = fig
        return {**metrics, **more}, figures
