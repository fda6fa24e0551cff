"""What every task shares, whatever model it drives: metric logging, the training step, the test outputs kept
for analysis and the normalisation buffers that checkpoints carry.

A task owns what is its own (targets, losses, metrics, baselines, test analysis, headline); what differs
between a window model and a whole-trial model lives in surgformer/regimes/ (window/, trial/), whose
classes combine a regime with each task (`surgformer.regimes.make_module`). The rest of the package asks the
module, never a task's name or a regime:
  make_datamodule   the data it reads (regime)            loss / evaluate   training loss; metrics (task x regime)
  baselines         trivial baselines on its test windows  analyse           test outputs -> metrics, figures
  headline          the metrics shown first                export_* / stream_adapter   export and streaming
"""

from __future__ import annotations

import dataclasses
import warnings

import lightning as L
import numpy as np
import torch
from torch import nn

from surgformer.data.schema import N_CLASSES
from surgformer.data.windows import WindowSpec, rate_step, samples
from surgformer.errors import ConfigError
from surgformer.models.ensemble import Ensemble
from surgformer.tasks.dataset import DatasetView
from surgformer.tasks.options import Options, check
from surgformer.tasks.shape import Shape

# TaskModule overrides transfer_batch_to_device on purpose; Lightning warns whenever a DataModule comes with it
warnings.filterwarnings("ignore", message=".*overridden `transfer_batch_to_device`.*")


class TaskModule(DatasetView, L.LightningModule):
    NAME = ""  # the task's config name
    OPTIONS: type[Options] = Options  # the task's options (surgformer/tasks/options.py), one dataclass per task
    REGIME = ""  # "window" | "trial": set by the regime class (surgformer/regimes/)
    PAST = 0  # samples before the observation the window needs (recognition: 1, for G[t])
    ONLINE_ONLY = True  # a whole-trial model of this task must be causal (it forecasts what it has not seen)
    REFIT_STATE: tuple[str, ...] = ("class_bias",)  # buffers fitted on the training split an older checkpoint may lack
    STREAM_INPUTS: tuple[str, ...] = ()  # what a stream must give each frame besides kinematics (gesture, future)
    STAGES = ("val", "test")
    # test-time options each run chooses on its validation trials (surgformer/calibrate.py): (option, values
    # tried, the validation metric that chooses), in the order they are chosen
    CALIBRATE: tuple[tuple[str, tuple, str], ...] = ()
    # each forecast metric and the baselines it must beat (reports: against the best of them, fold by fold)
    RIVALS: dict[str, tuple[str, ...]] = {}

    def __init__(self, net: nn.Module, shape: Shape, optim: dict | None = None, seed: int = 0, arm: str = "mtm",
                 features: str | list = "group", bodies: list | None = None, track: list | None = None,
                 table: dict | None = None):
        """`net`: the network the regime built from `shape` (regimes.make_module); `table`: data=table's map."""
        super().__init__()
        if type(shape.options) is not self.OPTIONS:
            raise TypeError(f"{type(self).__name__} takes {self.OPTIONS.__name__}, got {type(shape.options).__name__}")
        self.shape, self.options, self.spec = shape, shape.options, shape.spec
        self.model_cfg = dict(shape.model)
        self.optim = {"warmup": 2000, "lr_factor": 1.0, "betas": (0.9, 0.98), "eps": 1e-9, "lr": 5e-4,
                      "weight_decay": 0.0, **(optim or {})}
        self.n_feat, self.n_classes, self.hz = shape.n_feat, shape.n_classes, shape.hz
        self.ensemble = shape.ensemble  # K > 1: K models side by side (surgformer/models/ensemble.py)
        self.layout = table
        self.save_hyperparameters(ignore=["net", "shape"])
        self.hparams.update(shape.setup())
        self.net = net
        if isinstance(net, Ensemble):  # the task's combination of its members' outputs (it may read its priors)
            net.combine = self.combine_members
        self.metrics = nn.ModuleDict({s: nn.ModuleDict(self.make_metrics()) for s in self.STAGES})
        # normalisation of the training split, set by train() and saved in every checkpoint
        for name, dim in (("feat_mean", self.n_feat), ("feat_std", self.n_feat), ("pos_mean", 6), ("pos_std", 6)):
            self.register_buffer(name, torch.zeros(dim) if "mean" in name else torch.ones(dim))
        self.register_buffer("eye", torch.eye(self.n_classes), persistent=False)  # onehot by row lookup: one op
        # pooled training (data.pool): large negative for the gestures the target task's training trials lack, so
        # its outputs never name them (added to gesture logits outside training; zeros: no restriction)
        self.register_buffer("class_bias", torch.zeros(self.n_classes))
        self.outputs: dict = {}
        self.calibrated: dict = {}  # the test-time options chosen on the validation trials (calibrate.py)
        self.init_task()

    @classmethod
    def plan(cls, options: Options | None = None, model: dict | None = None, hz: int = 10, t_obs: float = 1.0,
             t_pred: float = 1.0, n_feat: int = 38, n_classes: int = N_CLASSES, ensemble: int = 1) -> Shape:
        """What this task's network is built from: the options as built and the window, checked."""
        if isinstance(ensemble, bool) or not isinstance(ensemble, int) or ensemble < 1:
            raise ConfigError(f"ensemble must be a whole number of members >= 1, got {ensemble!r}")
        options = cls.resolve(cls.OPTIONS() if options is None else options, ensemble)
        return Shape(options, cls.window(hz, t_obs, t_pred), dict(model or {}), hz, t_obs, t_pred, n_feat,
                     n_classes, ensemble)

    @classmethod
    def resolve(cls, options: Options, ensemble: int) -> Options:
        """The options as this task and regime build them (e.g. head=auto made concrete); ConfigError for a
        combination the regime cannot build. Runs before the network is built."""
        return options

    def init_task(self) -> None:
        """The task's own parameters and buffers, after the network (each class adds its own, then super's)."""

    # -- what each task (or its regime class) defines
    @classmethod
    def window(cls, hz: int, t_obs: float, t_pred: float) -> WindowSpec:
        spec = WindowSpec(cls.PAST, samples(t_obs, hz), samples(t_pred, hz))
        if spec.obs != spec.pred:  # one decoder output per decoder input position
            raise ConfigError(f"{cls.__name__} decodes T_pred from T_obs positions: data.t_obs and data.t_pred "
                              f"must give the same number of samples ({spec.obs} vs {spec.pred})")
        return spec

    @classmethod
    def build_net(cls, shape: Shape) -> nn.Module:
        """The network (the regime's model at the task's widths) for a planned module."""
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
    def rate_step(self) -> int:
        return rate_step(self.hz)

    def set_normalization(self, feat_norm, pos_norm) -> None:
        for name, value in (("feat_mean", feat_norm.mean), ("feat_std", feat_norm.std),
                            ("pos_mean", pos_norm.mean), ("pos_std", pos_norm.std)):
            getattr(self, name).copy_(torch.as_tensor(value))

    def fit_to(self, dm) -> None:
        """What the module takes from its training split before training: the normalisation (tasks add more)."""
        self.set_normalization(dm.feat_norm, dm.pos_norm)
        self.layout = getattr(dm, "layout", None) or self.layout  # gestures=auto: as the label tables name them
        self.class_bias.zero_()
        self.class_bias[len(self.class_names):] = -1e4  # a dataset of fewer labels: never one it does not have
        if (allowed := getattr(dm, "allowed_classes", None)) is not None:
            self.class_bias.fill_(-1e4)
            self.class_bias[torch.as_tensor(allowed)] = 0.0

    def set_test_option(self, key: str, value: str) -> None:
        """A test-time option from its text (surgformer.evaluate): parsed and checked by the options, then by the
        task and regime, set, recorded."""
        options = self.options.with_text(key, value)
        self.check_test_option(key, getattr(options, key))
        self.options = options
        self.hparams["options"] = options.as_dict()

    def check_test_option(self, key: str, value) -> None:
        """ConfigError for a value the option does not take (each task says which)."""

    def use_calibrated(self, values: dict) -> None:
        """The options it was configured with, and over them the test-time ones its validation trials chose."""
        configured = {k: v for k, v in self.hparams["options"].items() if k in self.options.fields()}
        chosen = {k: check(k, v, *self.options.fields()[k]) for k, v in values.items()}
        self.options = dataclasses.replace(self.options, **{**configured, **chosen})
        self.calibrated = dict(values)

    def tested_windows(self, dm) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """The last test loop's windows: CALIBRATE's metrics per window ({metric: [N]}, NaN: not scored), last
        observed samples [N]."""
        raise NotImplementedError

    def restrict(self, logits: torch.Tensor) -> torch.Tensor:
        """Gesture logits [..., C] limited to the target task's gestures (pooled training); as is in training,
        where the pooled tasks' frames need all of them."""
        return logits if self.training else logits + self.class_bias

    def onehot(self, g: torch.Tensor) -> torch.Tensor:
        return self.eye[g]

    def batch_size_of(self, batch) -> int:
        return len(batch["k"])

    def transfer_batch_to_device(self, batch, device, dataloader_idx):
        # batches are flat dicts of tensors: skip Lightning's generic collection walk (~5% of a CPU step)
        if device.type == "cpu":
            return batch
        return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}

    def train_loss(self, batch) -> torch.Tensor:
        """The loss a training step minimises; an ensemble's is the sum of its members' (one pass: member k reads
        copy k of the batch and learns from its own outputs only)."""
        if not isinstance(self.net, Ensemble):
            return self.loss(batch)
        with self.net.each():
            return self.loss(repeat_batch(batch, len(self.net))) * len(self.net)

    def training_step(self, batch, batch_idx):
        loss = self.train_loss(batch)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"training loss became {float(loss)} at step {self.global_step} (epoch "
                                     f"{self.current_epoch}): check the data for extreme values, or lower the "
                                     "learning rate")
        self.log("train/loss", loss / self.ensemble, on_step=True, on_epoch=True, prog_bar=True,
                 batch_size=self.batch_size_of(batch))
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

    # exact resume: dropout and the random start vector draw from the global RNG
    def on_save_checkpoint(self, checkpoint):
        checkpoint["rng_torch"] = torch.get_rng_state()
        checkpoint["surgformer"] = {"task": self.NAME, "arm": self.hparams.arm}  # checked when streaming
        if getattr(self, "data_identity", None):  # what it learnt from (run.data_identity): checked on resume
            checkpoint["surgformer"]["data"] = self.data_identity
        if self.layout:
            checkpoint["surgformer"]["table"] = self.layout
        if self.calibrated:
            checkpoint["surgformer"]["calibrated"] = self.calibrated

    def on_load_checkpoint(self, checkpoint):
        if "rng_torch" in checkpoint:
            torch.set_rng_state(checkpoint["rng_torch"])


def repeat_batch(batch: dict, k: int) -> dict:
    """A trial batch K times over (rows block by block); every loss is a mean over rows, so its value on this
    batch is the mean of the K members' losses."""
    return {key: v.repeat(k, *[1] * (v.dim() - 1)) if torch.is_tensor(v) else v * k for key, v in batch.items()}


def ce_sum(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Cross-entropy summed over the decoded steps, averaged over the batch."""
    return torch.nn.functional.cross_entropy(logits.transpose(1, 2), target, reduction="sum") / len(target)
