"""Thin LightningModules: one per task, all driving one model (the paper's Transformer, or an LSTM/TCN baseline).

Batches are the dicts of `surgformer.data.windows.WindowDataset`; each task only assembles its encoder and
decoder inputs, its loss and its metrics. Shared here: Adam + the Noam schedule, metric logging, the per-window
outputs of the test set (for plots and reports) and the normalisation buffers that checkpoints carry.
"""

from __future__ import annotations

import warnings

import lightning as L
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torchmetrics.classification import MulticlassAccuracy
from torchmetrics.regression import MeanAbsoluteError, MeanSquaredError

from surgformer.data.jigsaws import N_CLASSES, N_FEATURES
from surgformer.data.windows import WindowSpec, samples
from surgformer.models import ConfigError, Transformer, build_model

# TaskModule overrides transfer_batch_to_device on purpose; Lightning warns whenever a DataModule comes with it
warnings.filterwarnings("ignore", message=".*overridden `transfer_batch_to_device`.*")


def noam(step: int, d: int, warmup: int) -> float:
    """lr = d^-0.5 * min(step^-0.5, step * warmup^-1.5), step counted from 1."""
    step = max(step, 1)
    return d**-0.5 * min(step**-0.5, step * warmup**-1.5)


class TaskModule(L.LightningModule):
    PAST = 0  # samples before the observation the window needs (recognition: 1, for G[t])
    STAGES = ("val", "test")

    NAME = ""  # the task's config name
    ALIGNED = False  # baselines (LSTM/TCN) tag each input step (recognition) rather than forecast the window

    def __init__(self, model: dict | None = None, optim: dict | None = None, hz: int = 10, t_obs: float = 1.0,
                 t_pred: float = 1.0, n_feat: int = N_FEATURES, n_classes: int = N_CLASSES, seed: int = 0,
                 arm: str = "mtm", **task_kw):
        super().__init__()
        self.save_hyperparameters()
        self.model_cfg = dict(model or {})
        self.optim = {"warmup": 2000, "lr_factor": 1.0, "betas": (0.9, 0.98), "eps": 1e-9, **(optim or {})}
        self.n_feat, self.n_classes = n_feat, n_classes
        self.spec = self.window(hz, t_obs, t_pred)
        d_enc, d_dec, d_out = self.dims()
        self.net = build_model(self.model_cfg, d_enc, d_dec, d_out, max(self.spec.obs, self.spec.pred, 1),
                               aligned=self.ALIGNED)
        self.metrics = nn.ModuleDict({s: nn.ModuleDict(self.make_metrics()) for s in self.STAGES})
        # normalisation of the training split, set by train() and saved in every checkpoint
        for name, dim in (("feat_mean", n_feat), ("feat_std", n_feat), ("pos_mean", 6), ("pos_std", 6)):
            self.register_buffer(name, torch.zeros(dim) if "mean" in name else torch.ones(dim))
        self.register_buffer("eye", torch.eye(n_classes), persistent=False)  # onehot by row lookup: one op
        self.outputs: dict[str, list] = {}

    # -- what each task defines
    @classmethod
    def window(cls, hz: int, t_obs: float, t_pred: float) -> WindowSpec:
        spec = WindowSpec(cls.PAST, samples(t_obs, hz), samples(t_pred, hz))
        if spec.obs != spec.pred:  # one decoder output per decoder input position
            raise ConfigError(f"{cls.__name__} decodes T_pred from T_obs positions: data.t_obs and data.t_pred "
                              f"must give the same number of samples ({spec.obs} vs {spec.pred})")
        return spec

    def dims(self) -> tuple[int, int, int]:
        raise NotImplementedError

    def loss(self, batch) -> torch.Tensor:
        raise NotImplementedError

    def evaluate(self, batch, stage: str, batch_idx: int) -> torch.Tensor:
        """Update the stage's metrics, return the loss and keep the last-step outputs of each window."""
        raise NotImplementedError

    def make_metrics(self) -> dict:
        raise NotImplementedError

    def compute_metrics(self, stage: str) -> dict[str, float]:
        return {f"{stage}/{k}": float(m.compute()) for k, m in self.metrics[stage].items()}

    # -- shared machinery
    def set_normalization(self, feat_norm, pos_norm) -> None:
        for name, value in (("feat_mean", feat_norm.mean), ("feat_std", feat_norm.std),
                            ("pos_mean", pos_norm.mean), ("pos_std", pos_norm.std)):
            getattr(self, name).copy_(torch.as_tensor(value))

    def onehot(self, g: torch.Tensor) -> torch.Tensor:
        return self.eye[g]

    def transfer_batch_to_device(self, batch, device, dataloader_idx):
        # batches are flat dicts of tensors: skip Lightning's generic collection walk (~5% of a CPU step)
        if device.type == "cpu":
            return batch
        return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}

    def training_step(self, batch, batch_idx):
        loss = self.loss(batch)
        self.log("train/loss", loss, on_step=True, on_epoch=True, prog_bar=True, batch_size=len(batch["k"]))
        return loss

    def validation_step(self, batch, batch_idx):
        self.log("val/loss", self.evaluate(batch, "val", batch_idx), batch_size=len(batch["k"]))

    def test_step(self, batch, batch_idx):
        self.log("test/loss", self.evaluate(batch, "test", batch_idx), batch_size=len(batch["k"]))

    def _epoch_end(self, stage):
        self.log_dict(self.compute_metrics(stage))
        for m in self.metrics[stage].values():
            m.reset()

    def on_validation_epoch_end(self):
        self._epoch_end("val")

    def on_test_epoch_start(self):
        self.outputs = {}

    def on_test_epoch_end(self):
        self.final_test_metrics = self.compute_metrics("test")
        self._epoch_end("test")

    def keep(self, stage: str, batch, **arrays) -> None:
        if stage != "test":
            return
        for k, v in {"trial": batch["trial"], "t": batch["t"], **arrays}.items():
            self.outputs.setdefault(k, []).append(v.detach().cpu())

    def test_outputs(self) -> dict[str, np.ndarray]:
        return {k: torch.cat(v).numpy() for k, v in self.outputs.items()}

    def configure_optimizers(self):
        o = self.optim
        opt = torch.optim.Adam(self.parameters(), lr=1.0, betas=tuple(o["betas"]), eps=o["eps"],
                               foreach=True)  # one fused update per step also on CPU (the default is per tensor)
        d_dec = self.dims()[1]
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda s: o["lr_factor"] * noam(s + 1, d_dec, o["warmup"]))
        # the lr is logged by LearningRateMonitor at Lightning's logging interval under this name (a self.log
        # every step costs ~0.7 ms of Lightning bookkeeping, 3% of a recognition step)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step", "name": "train/lr"}}

    # exact resume: dropout and the random start vector draw from the global RNG
    def on_save_checkpoint(self, checkpoint):
        checkpoint["rng_torch"] = torch.get_rng_state()
        checkpoint["surgformer"] = {"task": self.NAME, "arm": self.hparams.arm}  # checked when streaming

    def on_load_checkpoint(self, checkpoint):
        if "rng_torch" in checkpoint:
            torch.set_rng_state(checkpoint["rng_torch"])


def _ce_sum(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Cross-entropy summed over the decoded steps, averaged over the batch."""
    return F.cross_entropy(logits.transpose(1, 2), target, reduction="sum") / len(target)


class _Gestures(TaskModule):
    def make_metrics(self):
        # equal-length windows: micro accuracy over all steps == mean over windows of per-window accuracy
        return {"acc": MulticlassAccuracy(self.n_classes, average="micro")}


class GestureRecognition(_Gestures):
    """K[t+1..t+T] -> G[t+1..t+T]. The paper's decoder: teacher forcing in training (decoder input G[t..t+T-1]);
    at test the first decoder input is a start vector and each prediction is fed back (autoregressive, cached
    keys/values). Beyond the paper (task.options): scheduled sampling in training, beam search at test, and a
    parallel decoder (no label input, one pass); LSTM/BiLSTM/TCN models tag each frame from the kinematics.
    The keyword defaults are the paper's recipe (autoregressive, random start, greedy); conf/task/gesture_recog.yaml
    sets the recommended parallel decoder (and, for the autoregressive one, zeros start and beam 4; measured in
    docs/knot_tying_louo.md), +experiment=paper_recog_* the paper's."""

    NAME = "gesture_recog"
    ALIGNED = True
    PAST = 1

    def __init__(self, start: str = "random", decoder: str = "autoregressive", scheduled_sampling: float = 0.0,
                 beam: int = 1, **kw):
        super().__init__(start=start, decoder=decoder, scheduled_sampling=scheduled_sampling, beam=beam, **kw)
        if decoder not in ("autoregressive", "parallel"):
            raise ConfigError(f"task.options.decoder must be autoregressive or parallel, got {decoder!r}")
        if start not in ("random", "zeros", "learned"):
            raise ConfigError(f"task.options.start must be random, zeros or learned, got {start!r}")
        if not 0.0 <= scheduled_sampling <= 1.0 or int(beam) < 1:
            raise ConfigError(f"task.options.scheduled_sampling must be in [0, 1] and beam >= 1, got "
                              f"{scheduled_sampling}, {beam}")
        if not self.autoregressive and scheduled_sampling > 0:
            raise ConfigError("scheduled sampling needs the autoregressive Transformer decoder")
        if self.autoregressive and not self.net.causal:
            raise ConfigError("gesture_recog needs model.causal=true: without the look-ahead mask teacher "
                              "forcing shows the decoder the very labels it must output")
        # beam search applies where labels are fed back: the parallel decoder and the taggers decode in one pass
        self.start, self.p_sample = start, float(scheduled_sampling)
        self.beam = int(beam) if self.autoregressive else 1
        self.start_vec = nn.Parameter(torch.zeros(self.n_classes), requires_grad=start == "learned")

    @property
    def autoregressive(self) -> bool:
        return isinstance(self.net, Transformer) and self.hparams.get("decoder", "autoregressive") == "autoregressive"

    @classmethod
    def window(cls, hz, t_obs, t_pred):
        return WindowSpec(cls.PAST, samples(t_obs, hz), 0)

    def dims(self):
        return self.n_feat, self.n_classes, self.n_classes

    def make_metrics(self):
        extra = {"acc_teacher_forced": MulticlassAccuracy(self.n_classes, average="micro")} if self.autoregressive \
            else {}
        return {**super().make_metrics(), **extra}

    def teacher_input(self, batch):
        return self.onehot(torch.cat([batch["g_prev"][:, None], batch["g_obs"][:, :-1]], 1))

    def parallel_logits(self, k: torch.Tensor) -> torch.Tensor:
        """One pass without label input: the decoder sees only its positional encodings (LSTM/TCN: ignored)."""
        return self.net(k, k.new_zeros(*k.shape[:2], self.n_classes))

    def sampling_prob(self) -> float:
        """Scheduled sampling (Bengio et al. 2015): the chance that a decoder input is the model's own label,
        rising linearly from 0 to task.options.scheduled_sampling over training."""
        if self.p_sample == 0.0 or self._trainer is None:
            return self.p_sample
        return self.p_sample * min(1.0, self.trainer.global_step / max(1, self.trainer.estimated_stepping_batches))

    def loss(self, batch):
        k, y = batch["k"], batch["g_obs"]
        if not self.autoregressive:
            return _ce_sum(self.parallel_logits(k), y)
        tgt, p = self.teacher_input(batch), self.sampling_prob()
        if p > 0:  # two-pass scheduled sampling for Transformers (Mihaylova & Martins 2019)
            with torch.no_grad():
                own = self.onehot(self.net(k, tgt).argmax(-1)[:, :-1])
            own = torch.cat([self.start_vector(len(y))[:, None], own], 1)  # at test step 0 gets the start vector
            tgt = torch.where(torch.rand(*y.shape, 1, device=k.device) < p, own, tgt)
        return _ce_sum(self.net(k, tgt), y)

    def start_vector(self, batch_size: int, generator: torch.Generator | None = None) -> torch.Tensor:
        if self.start == "random":  # the paper's R
            return torch.rand(batch_size, self.n_classes, generator=generator).to(self.start_vec.device)
        return self.start_vec.expand(batch_size, -1)

    @torch.inference_mode()  # cheaper per op than no_grad: ~20% of the cached decoding time at batch 64
    def decode(self, k: torch.Tensor, start: torch.Tensor, use_cache: bool = True) -> torch.Tensor:
        """Greedy autoregressive decoding; logits [B,T,16]. use_cache=False recomputes every prefix."""
        memory = self.net.encode(k)
        logits, x = [], start[:, None]
        if not use_cache:
            for _ in range(k.shape[1]):
                logits.append(self.net.decode(x, memory)[:, -1])
                x = torch.cat([x, self.onehot(logits[-1].argmax(-1))[:, None]], 1)
        else:
            cache, x = self.net.new_cache(), start
            for j in range(k.shape[1]):
                logits.append(self.net.decode_step(x, memory, j, cache))
                x = self.onehot(logits[-1].argmax(-1))
        return torch.stack(logits, 1)

    @torch.inference_mode()
    def beam_decode(self, k: torch.Tensor, start: torch.Tensor, width: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Beam search for the label sequence of highest total log-probability. Returns labels [B,T] and the
        distributions [B,T,16] the model gave at each step of the chosen sequence."""
        B, T, C = k.shape[0], k.shape[1], self.n_classes
        memory = self.net.encode(k).repeat_interleave(width, 0)
        cache, x = self.net.new_cache(), start.repeat_interleave(width, 0)
        score = torch.full((B, width), float("-inf"), device=k.device)
        score[:, 0] = 0.0  # one live hypothesis at the start
        labels = torch.zeros(B, width, 0, dtype=torch.long, device=k.device)
        dists = torch.zeros(B, width, 0, C, device=k.device)
        rows = torch.arange(B, device=k.device)[:, None] * width
        for j in range(T):
            logp = self.net.decode_step(x, memory, j, cache).log_softmax(-1).view(B, width, C)
            score, idx = (score[..., None] + logp).view(B, -1).topk(width, -1)
            parent, token = idx // C, idx % C
            self.net.reorder_cache(cache, (rows + parent).view(-1))
            labels = torch.cat([labels.gather(1, parent[..., None].expand_as(labels)), token[..., None]], 2)
            step = logp.gather(1, parent[..., None].expand(-1, -1, C)).exp()
            dists = torch.cat([dists.gather(1, parent[..., None, None].expand_as(dists)), step[:, :, None]], 2)
            x = self.onehot(token.view(-1))
        return labels[:, 0], dists[:, 0]  # topk is sorted: hypothesis 0 is the best

    def predict(self, k: torch.Tensor, start: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """End-to-end labels [B,T] and probabilities [B,T,16], with the configured decoder."""
        if not self.autoregressive:
            logits = self.parallel_logits(k)
        elif self.beam > 1:
            return self.beam_decode(k, start, self.beam)
        else:
            logits = self.decode(k, start)
        return logits.argmax(-1), logits.softmax(-1)

    def evaluate(self, batch, stage, batch_idx):
        k, y, m = batch["k"], batch["g_obs"], self.metrics[stage]
        if self.autoregressive:
            labels, probs = self.predict(k, self.start_vector(len(y), torch.Generator().manual_seed(batch_idx)))
            tf = self.net(k, self.teacher_input(batch))
            m["acc_teacher_forced"].update(tf.argmax(-1).flatten(), y.flatten())
            loss = _ce_sum(tf, y)
        else:
            logits = self.parallel_logits(k)
            labels, probs, loss = logits.argmax(-1), logits.softmax(-1), _ce_sum(logits, y)
        m["acc"].update(labels.flatten(), y.flatten())
        self.keep(stage, batch, pred=labels[:, -1], true=y[:, -1], probs=probs)
        return loss


class GesturePrediction(_Gestures):
    """K[t+1..t+T_obs] and current G[t+1..t+T_obs] -> future G[t+T_obs+1..t+T_obs+T_pred], one pass."""

    NAME = "gesture_pred"

    def __init__(self, hold_prior: bool = False, **kw):
        super().__init__(hold_prior=hold_prior, **kw)
        # not in the paper: a learned bonus on the last observed gesture's logit, so the model starts from
        # "the current gesture goes on" (a strong baseline 1 s ahead) and learns when it ends
        self.hold = nn.Parameter(torch.tensor(4.0)) if hold_prior else None

    def dims(self):
        return self.n_feat, self.n_classes, self.n_classes

    def forward_batch(self, batch):
        logits = self.net(batch["k"], self.onehot(batch["g_obs"]))
        if self.hold is not None:
            logits = logits + self.hold * self.onehot(batch["g_obs"][:, -1:])
        return logits

    def loss(self, batch):
        return _ce_sum(self.forward_batch(batch), batch["g_fut"])

    def evaluate(self, batch, stage, batch_idx):
        logits, y = self.forward_batch(batch), batch["g_fut"]
        self.metrics[stage]["acc"].update(logits.argmax(-1).flatten(), y.flatten())
        self.keep(stage, batch, pred=logits.argmax(-1)[:, -1], true=y[:, -1], probs=logits.softmax(-1))
        return _ce_sum(logits, y)


AXES = [f"{a}{arm}" for arm in (1, 2) for a in ("x", "y", "z", "d")]  # arm 1 = left, 2 = right


class TrajectoryPrediction(TaskModule):
    """[K, onehot G][t+1..t+T_obs] and [P[t+1..t+T_obs], onehot G[t+T_obs+1..]] -> P[t+T_obs+1..t+T_obs+T_pred].
    L2 loss summed over T_pred; metrics in mm at the last predicted step."""

    NAME = "traj_pred"

    def __init__(self, residual: bool = False, **kw):
        super().__init__(residual=residual, **kw)
        self.residual = residual

    def dims(self):
        return self.n_feat + self.n_classes, 6 + self.n_classes, 6

    def forward_batch(self, batch):
        src = torch.cat([batch["k"], self.onehot(batch["g_obs"])], -1)
        tgt = torch.cat([batch["p_obs"], self.onehot(batch["g_fut"])], -1)
        out = self.net(src, tgt)
        # residual: predict the displacement from the last observed position rather than where the tooltip is
        return out + batch["p_obs"][:, -1:] if self.residual else out

    def loss(self, batch):
        return ((self.forward_batch(batch) - batch["p_fut"]) ** 2).sum((1, 2)).mean()

    def make_metrics(self):
        return {"rmse": MeanSquaredError(squared=False, num_outputs=8), "mae": MeanAbsoluteError(num_outputs=8)}

    def to_mm(self, p: torch.Tensor) -> torch.Tensor:
        return p * self.pos_std + self.pos_mean

    @staticmethod
    def with_distance(p: torch.Tensor) -> torch.Tensor:
        """[.., 6] xyz left/right -> [.., 8] x1 y1 z1 d1 x2 y2 z2 d2, d = distance from the camera origin."""
        left, right = p[..., :3], p[..., 3:]
        return torch.cat([left, left.norm(dim=-1, keepdim=True), right, right.norm(dim=-1, keepdim=True)], -1)

    def evaluate(self, batch, stage, batch_idx):
        out = self.forward_batch(batch)
        pred, true = self.to_mm(out[:, -1]), self.to_mm(batch["p_fut"][:, -1])
        for m in self.metrics[stage].values():
            m.update(self.with_distance(pred), self.with_distance(true))
        self.keep(stage, batch, pred=pred, true=true, gesture=batch["g_fut"][:, -1],
                  held=self.to_mm(batch["p_obs"][:, -1]))  # the last observed position: constant-position guess
        return ((out - batch["p_fut"]) ** 2).sum((1, 2)).mean()

    def compute_metrics(self, stage):
        out = {}
        for name, m in self.metrics[stage].items():
            values = m.compute()
            out.update({f"{stage}/{name}_{a}": float(v) for a, v in zip(AXES, values)})
            out[f"{stage}/{name}_d"] = float(values[[3, 7]].mean())
        return out


TASKS = {"gesture_recog": GestureRecognition, "gesture_pred": GesturePrediction, "traj_pred": TrajectoryPrediction}
