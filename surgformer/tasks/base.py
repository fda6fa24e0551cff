"""What every task shares: the model it drives (a window model or a whole-trial one), Adam and its schedule,
metric logging, the test outputs kept for analysis, and the normalisation buffers that checkpoints carry.

A task owns everything specific to it; the rest of the package asks the task (never its name):
  make_datamodule   the data it reads (windows, or whole trials for a whole-trial model)
  loss / evaluate   training loss; validation and test metrics
  baselines         trivial baselines on exactly its test windows
  analyse           what its test outputs say about whole trials (metrics, figures, files)
  headline          the metrics a report or the console shows first, beside the baselines
  export_inputs / export_forward / stream_adapter   what it takes and gives when exported or streamed
"""

from __future__ import annotations

import warnings

import lightning as L
import numpy as np
import torch
from torch import nn

from surgformer.data.jigsaws import N_CLASSES, N_FEATURES, feature_columns
from surgformer.data.windows import WindowSpec, rate_step, samples
from surgformer.models import ConfigError, build_trial_model, build_window_model, is_whole_trial

# TaskModule overrides transfer_batch_to_device on purpose; Lightning warns whenever a DataModule comes with it
warnings.filterwarnings("ignore", message=".*overridden `transfer_batch_to_device`.*")


def noam(step: int, d: int, warmup: int) -> float:
    """lr = d^-0.5 * min(step^-0.5, step * warmup^-1.5), step counted from 1."""
    step = max(step, 1)
    return d**-0.5 * min(step**-0.5, step * warmup**-1.5)


class TaskModule(L.LightningModule):
    NAME = ""  # the task's config name
    PAST = 0  # samples before the observation the window needs (recognition: 1, for G[t])
    ALIGNED = False  # window baselines (LSTM/TCN) tag each input step (recognition) rather than forecast
    ONLINE_ONLY = True  # a whole-trial model of this task must be causal (it forecasts what it has not seen)
    REFINE = None  # what an MS-TCN refinement stage reads of the previous stage's output (None: the output)
    TEST_TIME: dict = {}  # options that change only how a trained model decodes (surgformer.evaluate)
    REFIT_STATE: tuple[str, ...] = ()  # buffers fitted on the training split that an older checkpoint may lack
    STREAM_INPUTS: tuple[str, ...] = ()  # what a stream must give each frame besides kinematics (gesture, future)
    STAGES = ("val", "test")

    def __init__(self, model: dict | None = None, optim: dict | None = None, hz: int = 10, t_obs: float = 1.0,
                 t_pred: float = 1.0, n_feat: int = N_FEATURES, n_classes: int = N_CLASSES, seed: int = 0,
                 arm: str = "mtm", features: str = "group", **task_kw):
        super().__init__()
        self.save_hyperparameters()
        self.model_cfg = dict(model or {})
        self.optim = {"warmup": 2000, "lr_factor": 1.0, "betas": (0.9, 0.98), "eps": 1e-9, "lr": 5e-4,
                      "weight_decay": 0.0, **(optim or {})}
        self.n_feat, self.n_classes, self.hz = n_feat, n_classes, hz
        self.spec = self.window(hz, t_obs, t_pred)
        self.whole_trial = is_whole_trial(self.model_cfg)
        if self.whole_trial:
            if self.ONLINE_ONLY and not self.model_cfg.get("causal", True):
                raise ConfigError(f"{self.NAME} forecasts frames it has not seen: its whole-trial model must be "
                                  "causal (model.causal=true)")
            d_in, d_out = self.trial_dims()
            self.net = build_trial_model(self.model_cfg, d_in, d_out, hz, self.REFINE)
        else:
            d_enc, d_dec, d_out = self.dims()
            self.net = build_window_model(self.model_cfg, d_enc, d_dec, d_out, max(self.spec.obs, self.spec.pred, 1),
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
        """Window models: encoder, decoder and output widths."""
        raise NotImplementedError

    def trial_dims(self) -> tuple[int, int]:
        """Whole-trial models: input and output width per frame."""
        raise NotImplementedError

    def loss(self, batch) -> torch.Tensor:
        raise NotImplementedError

    def evaluate(self, batch, stage: str, batch_idx: int) -> torch.Tensor:
        """Update the stage's metrics, return the loss and keep what the test analysis needs."""
        raise NotImplementedError

    def make_metrics(self) -> dict:
        raise NotImplementedError

    def headline(self) -> list[str]:
        """The metrics shown first (reports, the console), test metrics and their baselines."""
        raise NotImplementedError

    def baselines(self, dm) -> dict[str, float]:
        return {}

    def analyse(self, dm, out) -> tuple[dict, dict]:
        """(metrics, figures) from the test outputs; may write files into the run folder `out`."""
        return {}, {}

    def compute_metrics(self, stage: str) -> dict[str, float]:
        return {f"{stage}/{k}": float(m.compute()) for k, m in self.metrics[stage].items()}

    # -- shared machinery
    @property
    def columns(self) -> list[int]:
        """The 76-column kinematics columns the model reads, in order."""
        return [c for c, _, _ in feature_columns(self.hparams.arm, self.hparams.get("features", "group"))]

    @property
    def rate_step(self) -> int:
        return rate_step(self.hz)

    def make_datamodule(self, cv: dict, seed: int, **data):
        from surgformer.data.datamodule import TrialDataModule, WindowDataModule

        if self.whole_trial:
            return TrialDataModule(self.spec, cv=cv, seed=seed, **data)
        if any(v for v in (data.get("augment") or {}).values()):
            raise ConfigError("data.augment acts on whole-trial models (model=mstcn, long_transformer, trial_lstm); "
                              "window models read fixed windows")
        return WindowDataModule(self.spec, cv=cv, seed=seed, **data)

    def set_normalization(self, feat_norm, pos_norm) -> None:
        for name, value in (("feat_mean", feat_norm.mean), ("feat_std", feat_norm.std),
                            ("pos_mean", pos_norm.mean), ("pos_std", pos_norm.std)):
            getattr(self, name).copy_(torch.as_tensor(value))

    def fit_to(self, dm) -> None:
        """What the module takes from its training split before training: the normalisation (tasks add more)."""
        self.set_normalization(dm.feat_norm, dm.pos_norm)

    def normalise_frame(self, frame: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A raw 76-column frame -> (normalised model features, normalised tooltip positions)."""
        from surgformer.data.jigsaws import M_TO_MM, POSITION_COLS

        if not hasattr(self, "_frame_cols"):  # built once: this runs on every streamed frame
            self._frame_cols = (torch.tensor(self.columns), torch.tensor(POSITION_COLS[self.hparams.arm]))
        k = (frame[self._frame_cols[0]] - self.feat_mean) / self.feat_std
        p = (frame[self._frame_cols[1]] * M_TO_MM - self.pos_mean) / self.pos_std
        return k, p

    def onehot(self, g: torch.Tensor) -> torch.Tensor:
        return self.eye[g]

    def batch_size_of(self, batch) -> int:
        return len(batch["k"])

    def transfer_batch_to_device(self, batch, device, dataloader_idx):
        # batches are flat dicts of tensors: skip Lightning's generic collection walk (~5% of a CPU step)
        if device.type == "cpu":
            return batch
        return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}

    def training_step(self, batch, batch_idx):
        loss = self.loss(batch)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"training loss became {float(loss)} at step {self.global_step} (epoch "
                                     f"{self.current_epoch}): check the data for extreme values, or lower the "
                                     "learning rate")
        self.log("train/loss", loss, on_step=True, on_epoch=True, prog_bar=True, batch_size=self.batch_size_of(batch))
        return loss

    def validation_step(self, batch, batch_idx):
        self.log("val/loss", self.evaluate(batch, "val", batch_idx), batch_size=self.batch_size_of(batch))

    def test_step(self, batch, batch_idx):
        self.log("test/loss", self.evaluate(batch, "test", batch_idx), batch_size=self.batch_size_of(batch))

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
        """Window models: per-window test outputs, concatenated by test_outputs()."""
        if stage != "test":
            return
        for k, v in {"trial": batch["trial"], "t": batch["t"], **arrays}.items():
            self.outputs.setdefault(k, []).append(v.detach().cpu())

    def keep_trials(self, stage: str, batch, **arrays) -> None:
        """Whole-trial models: each test trial's outputs [length, ...] (unpadded), kept as numpy per trial."""
        if stage != "test":
            return
        for j, (trial, n) in enumerate(zip(batch["trial"].tolist(), batch["length"].tolist())):
            self.outputs[trial] = {k: v[j, :n].detach().cpu().numpy() for k, v in arrays.items()}

    def test_outputs(self) -> dict:
        if self.whole_trial:
            return self.outputs
        return {k: torch.cat(v).numpy() for k, v in self.outputs.items()}

    def configure_optimizers(self):
        o = self.optim
        if self.whole_trial:  # few steps an epoch (a batch is a few trials): a constant rate, as MS-TCN
            opt = torch.optim.Adam(self.parameters(), lr=o["lr"], betas=tuple(o["betas"]), eps=o["eps"],
                                   weight_decay=o["weight_decay"], foreach=True)
            return opt
        opt = torch.optim.Adam(self.parameters(), lr=1.0, betas=tuple(o["betas"]), eps=o["eps"],
                               weight_decay=o["weight_decay"],
                               foreach=True)  # one fused update per step also on CPU (the default is per tensor)
        d_dec = self.dims()[1]
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda s: o["lr_factor"] * noam(s + 1, d_dec, o["warmup"]))
        # the lr is logged by LearningRateMonitor at Lightning's logging interval under this name (a self.log
        # every step costs ~0.7 ms of Lightning bookkeeping, 3% of a recognition step)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step", "name": "train/lr"}}

    # -- whole-trial helpers
    def trial_windows(self, n: int) -> np.ndarray:
        """Index (at the model's rate) of the last observed sample of every window of one trial of n samples:
        whole-trial outputs are scored on exactly the windows the window models see."""
        s = self.spec
        return np.arange(n - s.span + 1) + s.past + s.obs - 1

    # -- export and streaming
    def export_inputs(self, batch: int = 2) -> tuple:
        """Example inputs of export_forward (normalised, as the module takes them)."""
        raise NotImplementedError

    def export_forward(self, *inputs):
        raise NotImplementedError

    def stream_adapter(self, jit: bool = True, start_seed: int = 0):
        from surgformer.stream import TrialAdapter, WindowAdapter

        return TrialAdapter(self) if self.whole_trial else WindowAdapter(self, jit=jit, start_seed=start_seed)

    # exact resume: dropout and the random start vector draw from the global RNG
    def on_save_checkpoint(self, checkpoint):
        checkpoint["rng_torch"] = torch.get_rng_state()
        checkpoint["surgformer"] = {"task": self.NAME, "arm": self.hparams.arm}  # checked when streaming

    def on_load_checkpoint(self, checkpoint):
        if "rng_torch" in checkpoint:
            torch.set_rng_state(checkpoint["rng_torch"])


def ce_sum(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Cross-entropy summed over the decoded steps, averaged over the batch."""
    return torch.nn.functional.cross_entropy(logits.transpose(1, 2), target, reduction="sum") / len(target)
