"""Thin LightningModules: one per task, all driving the same Transformer (SPEC.md's task table).

Batches are the dicts of `surgformer.data.windows.WindowDataset`; each task only assembles its encoder and
decoder inputs, its loss and its metrics. Shared here: Adam + the Noam schedule, metric logging, the per-window
outputs of the test set (for plots and reports) and the normalisation buffers that checkpoints carry.
"""

from __future__ import annotations

import lightning as L
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torchmetrics.classification import MulticlassAccuracy
from torchmetrics.regression import MeanAbsoluteError, MeanSquaredError

from surgformer.data.jigsaws import N_CLASSES, N_FEATURES
from surgformer.data.windows import WindowSpec, samples
from surgformer.models.transformer import ConfigError, Transformer


def noam(step: int, d: int, warmup: int) -> float:
    """lr = d^-0.5 * min(step^-0.5, step * warmup^-1.5), step counted from 1."""
    step = max(step, 1)
    return d**-0.5 * min(step**-0.5, step * warmup**-1.5)


class TaskModule(L.LightningModule):
    PAST = 0  # samples before the observation the window needs (recognition: 1, for G[t])
    STAGES = ("val", "test")

    NAME = ""  # the task's config name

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
        self.net = Transformer(d_enc, d_dec, d_out, max_len=max(self.spec.obs, self.spec.pred, 1) + 1,
                               **self.model_cfg)
        self.metrics = nn.ModuleDict({s: nn.ModuleDict(self.make_metrics()) for s in self.STAGES})
        # normalisation of the training split, set by train() and saved in every checkpoint
        for name, dim in (("feat_mean", n_feat), ("feat_std", n_feat), ("pos_mean", 6), ("pos_std", 6)):
            self.register_buffer(name, torch.zeros(dim) if "mean" in name else torch.ones(dim))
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
        return F.one_hot(g, self.n_classes).float()

    def training_step(self, batch, batch_idx):
        loss = self.loss(batch)
        self.log("train/loss", loss, on_step=True, on_epoch=True, prog_bar=True, batch_size=len(batch["k"]))
        self.log("train/lr", self.optimizers().param_groups[0]["lr"], on_step=True, on_epoch=False)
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
        opt = torch.optim.Adam(self.parameters(), lr=1.0, betas=tuple(o["betas"]), eps=o["eps"])
        d_dec = self.net.d_dec
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda s: o["lr_factor"] * noam(s + 1, d_dec, o["warmup"]))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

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
    """K[t+1..t+T] -> G[t+1..t+T]. Teacher forcing in training (decoder input G[t..t+T-1]); at test the first
    decoder input is a start vector and each prediction is fed back (autoregressive, cached keys/values)."""

    NAME = "gesture_recog"

    PAST = 1

    def __init__(self, start: str = "random", **kw):
        super().__init__(start=start, **kw)
        if not self.net.causal:
            raise ConfigError("gesture_recog needs model.causal=true: without the look-ahead mask teacher "
                              "forcing shows the decoder the very labels it must output")
        if start not in ("random", "zeros", "learned"):
            raise ConfigError(f"task.start must be random, zeros or learned, got {start!r}")
        self.start = start
        self.start_vec = nn.Parameter(torch.zeros(self.n_classes), requires_grad=start == "learned")

    @classmethod
    def window(cls, hz, t_obs, t_pred):
        return WindowSpec(cls.PAST, samples(t_obs, hz), 0)

    def dims(self):
        return self.n_feat, self.n_classes, self.n_classes

    def make_metrics(self):
        return {**super().make_metrics(), "acc_teacher_forced": MulticlassAccuracy(self.n_classes, average="micro")}

    def teacher_input(self, batch):
        return self.onehot(torch.cat([batch["g_prev"][:, None], batch["g_obs"][:, :-1]], 1))

    def loss(self, batch):
        return _ce_sum(self.net(batch["k"], self.teacher_input(batch)), batch["g_obs"])

    def start_vector(self, batch_size: int, generator: torch.Generator | None = None) -> torch.Tensor:
        if self.start == "random":  # the paper's R
            return torch.rand(batch_size, self.n_classes, generator=generator).to(self.start_vec.device)
        return self.start_vec.expand(batch_size, -1)

    @torch.no_grad()
    def decode(self, k: torch.Tensor, start: torch.Tensor, use_cache: bool = True) -> torch.Tensor:
        """Greedy autoregressive decoding; logits [B,T,16]. use_cache=False recomputes every prefix."""
        memory = self.net.encode(k)
        x, T = start[:, None], k.shape[1]
        cache = self.net.new_cache() if use_cache else None
        logits = []
        for j in range(T):
            step = (self.net.decode_step(x[:, -1:], memory, j, cache) if use_cache
                    else self.net.decode(x, memory)[:, -1])
            logits.append(step)
            x = torch.cat([x, self.onehot(step.argmax(-1))[:, None]], 1)
        return torch.stack(logits, 1)

    def evaluate(self, batch, stage, batch_idx):
        y = batch["g_obs"]
        tf = self.net(batch["k"], self.teacher_input(batch))
        ar = self.decode(batch["k"], self.start_vector(len(y), torch.Generator().manual_seed(batch_idx)))
        m = self.metrics[stage]
        m["acc_teacher_forced"].update(tf.argmax(-1).flatten(), y.flatten())
        m["acc"].update(ar.argmax(-1).flatten(), y.flatten())
        self.keep(stage, batch, pred=ar.argmax(-1)[:, -1], true=y[:, -1])
        return _ce_sum(tf, y)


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
        self.keep(stage, batch, pred=logits.argmax(-1)[:, -1], true=y[:, -1])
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
        self.keep(stage, batch, pred=pred, true=true)
        return ((out - batch["p_fut"]) ** 2).sum((1, 2)).mean()

    def compute_metrics(self, stage):
        out = {}
        for name, m in self.metrics[stage].items():
            values = m.compute()
            out.update({f"{stage}/{name}_{a}": float(v) for a, v in zip(AXES, values)})
            out[f"{stage}/{name}_d"] = float(values[[3, 7]].mean())
        return out


TASKS = {"gesture_recog": GestureRecognition, "gesture_pred": GesturePrediction, "traj_pred": TrajectoryPrediction}
