"""The window regime: a model that reads one window of T_obs samples (the paper's Transformer, the LSTM /
BiLSTM / TCN baselines) and tags or forecasts it.

What differs from a whole-trial model lives here, in one place: stride-1 window batches (WindowDataModule),
the paper's Noam schedule, per-window test outputs and how they become per-trial labels, the Transformer's
decoding for each task, the cascade's window forecasts, and the streaming adapter (the rolling window, a
TorchScript trace at batch 1). `WindowRegime` is the generic part; each task's window class below holds only
how that task's batch meets the window model.
"""

from __future__ import annotations

import logging
from collections import deque

import numpy as np
import torch
from torchmetrics import MeanMetric
from torchmetrics.classification import MulticlassAccuracy
from torchmetrics.regression import MeanAbsoluteError, MeanSquaredError

from surgformer import segmental
from surgformer.data.datamodule import WindowDataModule
from surgformer.errors import ConfigError
from surgformer.metrics import AXES, D_COLUMNS, tooltip_distance, with_distance
from surgformer.models import Transformer, build_window_model
from surgformer.tasks.base import Exportable, ce_sum, trace
from surgformer.tasks.prediction import GesturePrediction
from surgformer.tasks.recognition import GestureRecognition
from surgformer.tasks.trajectory import TrajectoryPrediction

log = logging.getLogger("surgformer")


def noam(step: int, d: int, warmup: int) -> float:
    """lr = d^-0.5 * min(step^-0.5, step * warmup^-1.5), step counted from 1 (the paper's schedule)."""
    step = max(step, 1)
    return d**-0.5 * min(step**-0.5, step * warmup**-1.5)


class WindowRegime:
    """Mixed in before a task: the window model, its data, optimiser, kept outputs and streaming."""

    REGIME = "window"
    ALIGNED = False  # the LSTM/TCN baselines tag each input step (recognition) rather than forecast
    FIRST_OUTPUT = 0  # output step 0 lies this many samples after the window's first observed one

    def dims(self) -> tuple[int, int, int]:
        """Encoder, decoder and output widths."""
        raise NotImplementedError

    def build_net(self):
        if self.ensemble > 1:
            raise ConfigError(f"ensemble={self.ensemble} needs a whole-trial model (model=mstcn, the default, or "
                              "another; docs/tasks.md): a window model is one network, set ensemble=1")
        d_enc, d_dec, d_out = self.dims()
        return build_window_model(self.model_cfg, d_enc, d_dec, d_out, max(self.spec.obs, self.spec.pred, 1),
                                  aligned=self.ALIGNED)

    def check_widths(self, d_enc: int, d_dec: int) -> None:
        """task.d_enc / d_dec (what head-count grids divide) must be what this model builds."""
        if self.dims()[:2] != (d_enc, d_dec):
            raise ConfigError(f"task.d_enc/d_dec = {d_enc}/{d_dec} but {self.NAME} builds {self.dims()[:2]}")

    def make_datamodule(self, cv: dict, seed: int, **data):
        if any(v for v in (data.pop("augment", None) or {}).values()):  # the task's default: not for windows
            log.info("data.augment acts on whole-trial models: the window model reads the windows as recorded")
        for key in ("trials_per_batch", "crop_s", "t_obs", "t_pred"):  # whole trials only; the window spec's
            data.pop(key, None)
        return WindowDataModule(self.spec, cv=cv, seed=seed, **data)

    def configure_optimizers(self):
        o = self.optim
        opt = torch.optim.Adam(self.parameters(), lr=1.0, betas=tuple(o["betas"]), eps=o["eps"],
                               weight_decay=o["weight_decay"],
                               foreach=True)  # one fused update per step also on CPU (the default is per tensor)
        d_dec = self.dims()[1]
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: o["lr_factor"] * noam(s + 1, d_dec, o["warmup"]))
        # the lr is logged by LearningRateMonitor at Lightning's logging interval under this name (a self.log
        # every step costs ~0.7 ms of Lightning bookkeeping, 3% of a recognition step)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step", "name": "train/lr"}}

    def keep(self, stage: str, batch, **arrays) -> None:
        """Per-window test outputs, concatenated by test_outputs()."""
        if stage != "test":
            return
        for k, v in {"trial": batch["trial"], "t": batch["t"], **arrays}.items():
            self.outputs.setdefault(k, []).append(v.detach().cpu())

    def test_outputs(self) -> dict:
        return {k: torch.cat(v).numpy() for k, v in self.outputs.items()}

    def trial_labels(self, dm) -> dict[str, dict]:
        """Gesture tasks: online (window ending at each frame) and offline (windows averaged) labels per trial,
        at the model's rate."""
        trials, _ = segmental.whole_trials(self.test_outputs(), dm.seqs, self.FIRST_OUTPUT)
        return {name: {"online": tr["online"], "offline": tr["offline"], "ground truth": tr["true"],
                       "metrics": tr["metrics"], "hz": dm.hz} for name, tr in trials.items()}

    def stream_adapter(self, jit: bool = True, start_seed: int = 0):
        return WindowAdapter(self, jit=jit, start_seed=start_seed)

    def stream_frames(self, n: int, window_frames: int) -> int:
        """Frames of an n-frame trial a latency benchmark streams: a window model's work does not grow."""
        return min(n, window_frames)


class WindowAdapter:
    """Streaming: the last T_obs samples (normalised) and the task's traced forward at batch 1."""

    def __init__(self, module, jit: bool = True, start_seed: int = 0):
        self.m = module
        # TorchScript at batch 1: the same arithmetic without Python's per-op cost (recognition's 30 decoder steps)
        self.net = trace(module, batch=1, optimize=True) if jit else Exportable(module)
        n = module.spec.obs
        self.k, self.p, self.g = deque(maxlen=n), deque(maxlen=n), deque(maxlen=n)
        self.context = {}
        if hasattr(module, "start_vector"):  # a fixed start vector, so a replay is reproducible
            self.context["start"] = module.start_vector(1, torch.Generator().manual_seed(start_seed))

    def reset(self) -> None:
        self.k.clear(), self.p.clear(), self.g.clear()

    def step(self, k, p, gesture, future):
        self.k.append(k)
        self.p.append(p)
        if gesture is not None:
            self.g.append(int(gesture))
        if len(self.k) < self.m.spec.obs:
            return None
        ctx = dict(self.context, g=torch.tensor([list(self.g)]) if self.g else None,
                   p=torch.stack(tuple(self.p))[None], future=future)
        return self.m.stream_window(self.net, torch.stack(tuple(self.k))[None], ctx)


def gesture_metrics(n_classes: int) -> dict:
    # equal-length windows: micro accuracy over all steps == mean over windows of per-window accuracy
    return {"acc": MulticlassAccuracy(n_classes, average="micro")}


class WindowRecognition(WindowRegime, GestureRecognition):
    """The paper's decoder: teacher forcing in training (decoder input G[t..t+T-1]); at test the first decoder
    input is a start vector and each prediction is fed back (autoregressive, cached keys/values). Beyond the
    paper: scheduled sampling in training, beam search at test, and a parallel decoder (no label input, one
    pass); LSTM/BiLSTM/TCN models tag each frame from the kinematics."""

    ALIGNED = True

    def init_task(self):
        super().init_task()
        o = self.options
        if o.filter != "none":
            raise ConfigError("task.options.filter=hmm acts on whole-trial recognisers (model=mstcn, ...)")
        if not self.autoregressive and o.scheduled_sampling > 0:
            raise ConfigError("scheduled sampling needs the autoregressive Transformer decoder")
        if self.autoregressive and not self.net.causal:
            raise ConfigError("gesture_recog needs model.causal=true: without the look-ahead mask teacher "
                              "forcing shows the decoder the very labels it must output")
        self.start_vec = torch.nn.Parameter(torch.zeros(self.n_classes), requires_grad=o.start == "learned")

    @property
    def autoregressive(self) -> bool:
        return isinstance(self.net, Transformer) and self.options.decoder == "autoregressive"

    @property
    def beam(self) -> int:
        """Beam search applies where labels are fed back: the parallel decoder and the taggers decode in one pass."""
        return self.options.beam if self.autoregressive else 1

    def dims(self):
        return self.n_feat, self.n_classes, self.n_classes

    def make_metrics(self):
        extra = {"acc_teacher_forced": MulticlassAccuracy(self.n_classes, average="micro")} if self.autoregressive \
            else {}
        return {**gesture_metrics(self.n_classes), **extra}

    def teacher_input(self, batch):
        return self.onehot(torch.cat([batch["g_prev"][:, None], batch["g_obs"][:, :-1]], 1))

    def parallel_logits(self, k: torch.Tensor) -> torch.Tensor:
        """One pass without label input: the decoder sees only its positional encodings (LSTM/TCN: ignored)."""
        return self.restrict(self.net(k, k.new_zeros(*k.shape[:2], self.n_classes)))

    def sampling_prob(self) -> float:
        """Scheduled sampling (Bengio et al. 2015): the chance that a decoder input is the model's own label,
        rising linearly from 0 to task.options.scheduled_sampling over training."""
        p = self.options.scheduled_sampling
        if p == 0.0 or self._trainer is None:
            return p
        return p * min(1.0, self.trainer.global_step / max(1, self.trainer.estimated_stepping_batches))

    def start_vector(self, batch_size: int, generator: torch.Generator | None = None) -> torch.Tensor:
        if self.options.start == "random":  # the paper's R
            return torch.rand(batch_size, self.n_classes, generator=generator).to(self.start_vec.device)
        return self.start_vec.expand(batch_size, -1)

    def loss(self, batch):
        k, y = batch["k"], batch["g_obs"]
        if not self.autoregressive:
            return ce_sum(self.parallel_logits(k), y)
        tgt, p = self.teacher_input(batch), self.sampling_prob()
        if p > 0:  # two-pass scheduled sampling for Transformers (Mihaylova & Martins 2019)
            with torch.no_grad():
                own = self.onehot(self.net(k, tgt).argmax(-1)[:, :-1])
            own = torch.cat([self.start_vector(len(y))[:, None], own], 1)  # at test step 0 gets the start vector
            tgt = torch.where(torch.rand(*y.shape, 1, device=k.device) < p, own, tgt)
        return ce_sum(self.net(k, tgt), y)

    def predict(self, k: torch.Tensor, start: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """End-to-end labels [B,T] and probabilities [B,T,16], with the configured decoder."""
        if not self.autoregressive:
            logits = self.parallel_logits(k)
        elif self.beam > 1:
            return self.net.beam_search(k, start, self.beam, bias=self.class_bias)
        else:
            logits = self.net.generate(k, start, bias=self.class_bias)
        return logits.argmax(-1), logits.softmax(-1)

    def evaluate(self, batch, stage, batch_idx):
        k, y, m = batch["k"], batch["g_obs"], self.metrics[stage]
        if self.autoregressive:
            labels, probs = self.predict(k, self.start_vector(len(y), torch.Generator().manual_seed(batch_idx)))
            tf = self.net(k, self.teacher_input(batch))
            m["acc_teacher_forced"].update(tf.argmax(-1).flatten(), y.flatten())
            loss = ce_sum(tf, y)
        else:
            logits = self.parallel_logits(k)
            labels, probs, loss = logits.argmax(-1), logits.softmax(-1), ce_sum(logits, y)
        m["acc"].update(labels.flatten(), y.flatten())
        self.keep(stage, batch, pred=labels[:, -1], true=y[:, -1], probs=probs)
        return loss

    def baselines(self, dm):
        """Majority class of the training frames and the previous frame's true label (what the teacher-forced
        decoder is shown: it bounds teacher-forced accuracy, not end-to-end accuracy), on the test windows."""
        labels = dm.seqs.labels
        s, starts = dm.spec, dm.split.test
        obs = starts[:, None] + s.past + np.arange(s.obs)
        target = labels[obs]
        return {"baseline/majority/acc": float((target == self.majority(dm)).mean()),
                "baseline/previous_frame_teacher_forced/acc": float((labels[obs - 1] == target).mean())}

    def online_labels(self, dm) -> dict[int, np.ndarray]:
        """Each test trial's labels as known live (frame f from the window ending at f), at the model's rate,
        segmental.NONE where there is none yet: what the cascade feeds the next stage."""
        o = self.test_outputs()
        steps = np.arange(o["probs"].shape[1])
        out = {}
        for t in np.unique(o["trial"]):
            sel = o["trial"] == t
            n = int(dm.seqs.offsets[t + 1] - dm.seqs.offsets[t])
            out[int(t)] = segmental.frame_labels(o["t"][sel][:, None] + steps, o["probs"][sel], n)[0]
        return out

    def timeline_title(self) -> str:
        return "recognition, online (window ending at each frame) and offline (windows averaged)"

    @torch.no_grad()
    def frame_posteriors(self, kin: np.ndarray, batch: int = 256) -> np.ndarray:
        """A recording's raw 30 Hz kinematics [n,76] -> posteriors [n,16] at 30 Hz: each frame's from the window
        ending there (online), held between samples; NaN before the first full window."""
        step, T = self.rate_step, self.spec.obs
        k, _ = self.normalise_frame(torch.from_numpy(np.asarray(kin[::step], dtype=np.float32)))
        out = np.full((len(k), self.n_classes), np.nan, dtype=np.float32)
        if len(k) >= T:
            windows = k.unfold(0, T, 1).transpose(1, 2)  # [W,T,F], window w ends at sample w + T - 1
            start = self.start_vector(1, torch.Generator().manual_seed(0))
            probs = [self.predict(w, start.expand(len(w), -1))[1][:, -1] for w in windows.split(batch)]
            out[T - 1:] = torch.cat(probs).numpy()
        return np.repeat(out, step, 0)[: len(kin)]

    def export_inputs(self, batch=2):
        return torch.randn(batch, self.spec.obs, self.n_feat), torch.rand(batch, self.n_classes)

    def export_forward(self, k, start):
        """(k [B,T,F], start [B,16]) -> logits [B,T,16], greedy (beam search is for offline evaluation)."""
        return self.net.generate(k, start, bias=self.class_bias) if self.autoregressive else self.parallel_logits(k)

    def stream_window(self, net, k, context):
        probs = net(k, context["start"])[0, -1].softmax(-1)
        return {"gesture": int(probs.argmax()), "probs": probs.numpy()}


class WindowPrediction(WindowRegime, GesturePrediction):
    """K[t+1..t+T_obs] and current G[t+1..t+T_obs] -> future G[t+T_obs+1..t+T_obs+T_pred], one pass (the
    paper); `head=auto` is the classifier (a window has no duration to read)."""

    DURATION_ONLY = ("switch_margin", "change_temperature", "pace_prior_s")  # test-time options it has no use for

    def resolve(self, options):
        if options.head == "duration":
            raise ConfigError("task.options.head=duration needs a whole-trial model (model=mstcn, ...)")
        return super().resolve(options)

    def check_test_option(self, key, value):
        if key in self.DURATION_ONLY:
            raise ConfigError(f"{key} changes the whole-trial predictors' duration head, not a window model's")

    @property
    def FIRST_OUTPUT(self) -> int:
        return self.spec.obs

    def dims(self):
        return self.n_feat, self.n_classes, self.n_classes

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
        out = {i: np.full((int(dm.seqs.offsets[i + 1] - dm.seqs.offsets[i]), P), segmental.NONE)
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


class WindowTrajectory(WindowRegime, TrajectoryPrediction):
    """[K, onehot G][t+1..t+T_obs] and [P[t+1..t+T_obs], onehot G[t+T_obs+1..]] -> P[t+T_obs+1..t+T_obs+T_pred]
    (the paper). `relative`: positions relative to the last observed one, in the encoder's kinematics too."""

    def resolve(self, options):
        if options.modes != 1:
            raise ConfigError("task.options.modes > 1 (several hypotheses of the path) needs a whole-trial model "
                              "(model=mstcn, ...): the paper's window Transformer decodes one path")
        return options

    def check_test_option(self, key, value):
        if key in ("correction_scale", "point", "hypotheses"):
            raise ConfigError(f"{key} changes the whole-trial trajectory models, not a window model")

    def dims(self):
        return self.n_feat + self.n_classes, 6 + self.n_classes, 6

    def make_metrics(self):
        return {"rmse": MeanSquaredError(squared=False, num_outputs=8), "mae": MeanAbsoluteError(num_outputs=8),
                "fde": MeanMetric(), "ade": MeanMetric()}

    def forward_batch(self, batch):
        k, p_obs, last = batch["k"], batch["p_obs"], batch["p_obs"][:, -1:]
        if self.relative:  # positions relative to the last observed one, everywhere
            k = k.clone()
            k[..., self.pos_feats] = k[..., self.pos_feats] - k[:, -1:, self.pos_feats]
            p_obs = p_obs - last
        src = torch.cat([k, self.onehot(batch["g_obs"])], -1)
        tgt = torch.cat([p_obs, self.onehot(batch["g_fut"])], -1)
        out = self.net(src, tgt)
        # residual: predict the displacement from the last observed position rather than where the tooltip is
        if self.residual:
            out = out + last + self.guess(batch["p_obs"][:, -1], batch["p_obs"][:, -2])
        return out

    def loss(self, batch):
        return ((self.forward_batch(batch) - batch["p_fut"]) ** 2).sum((1, 2)).mean()

    def evaluate(self, batch, stage, batch_idx):
        out = self.forward_batch(batch)
        path, true_path = self.to_mm(out), self.to_mm(batch["p_fut"])
        pred, true = path[:, -1], true_path[:, -1]
        m = self.metrics[stage]
        for name in ("rmse", "mae"):
            m[name].update(with_distance(pred), with_distance(true))
        dist = tooltip_distance(path, true_path)
        m["fde"].update(dist[:, -1].mean(-1))
        m["ade"].update(dist.mean((1, 2)))
        self.keep(stage, batch, pred=pred, true=true, gesture=batch["g_fut"][:, -1],
                  held=self.to_mm(batch["p_obs"][:, -1]))  # the last observed position: constant-position guess
        return ((out - batch["p_fut"]) ** 2).sum((1, 2)).mean()

    def compute_metrics(self, stage):
        out = {}
        for name in ("rmse", "mae"):
            values = self.metrics[stage][name].compute()
            out.update({f"{stage}/{name}_{a}": float(v) for a, v in zip(AXES, values)})
            out[f"{stage}/{name}_d"] = float(values[D_COLUMNS].mean())
        for name in ("fde", "ade"):
            out[f"{stage}/{name}"] = float(self.metrics[stage][name].compute())
        return out

    def window_outputs(self):
        return self.test_outputs()

    @torch.no_grad()
    def paths(self, dm, current: dict[int, np.ndarray] | None = None,
              future: dict[int, np.ndarray] | None = None) -> tuple[dict[int, np.ndarray], dict[int, tuple]]:
        """TrajectoryPrediction.paths, from this regime's batches (one path: no mixtures)."""
        obs, out = self.spec.obs, self.no_paths(dm)
        for batch in dm.test_dataloader():
            rows = list(zip(batch["trial"].tolist(), batch["t"].tolist()))
            g_obs, g_fut = batch["g_obs"], batch["g_fut"]
            if current is not None:
                g_obs = torch.stack([torch.from_numpy(current[tr][t: t + obs]) for tr, t in rows])
                g_fut = torch.stack([torch.from_numpy(future[tr][t + obs - 1]) for tr, t in rows])
            ok = ((g_obs >= 0).all(1) & (g_fut >= 0).all(1)).tolist()
            mm = self.to_mm(self.forward_batch(dict(batch, g_obs=g_obs.clamp(min=0), g_fut=g_fut.clamp(min=0))))
            for j, (tr, t) in enumerate(rows):
                if ok[j]:
                    out[tr][t + obs - 1] = mm[j].numpy()
        return out, {}

    def export_inputs(self, batch=2):
        s, c = self.spec, self.n_classes
        return (torch.randn(batch, s.obs, self.n_feat), torch.randint(0, c, (batch, s.obs)),
                torch.randn(batch, s.obs, 6), torch.randint(0, c, (batch, s.pred)))

    def export_forward(self, k, g, p, g_fut):
        """(k [B,T,F], g_obs [B,T], p_obs [B,T,6], g_fut [B,T_pred]) -> future positions in mm [B,T_pred,6]."""
        return self.to_mm(self.forward_batch({"k": k, "g_obs": g, "p_obs": p, "g_fut": g_fut}))

    def stream_window(self, net, k, context):
        fut = torch.as_tensor(np.asarray(context["future"], dtype=np.int64))[None]
        if fut.shape != (1, self.spec.pred):
            raise ValueError(f"traj_pred needs {self.spec.pred} future gestures, got {tuple(fut.shape[1:])}")
        return {"future_positions_mm": net(k, context["g"], context["p"], fut)[0].numpy()}


MODULES = {c.NAME: c for c in (WindowRecognition, WindowPrediction, WindowTrajectory)}
