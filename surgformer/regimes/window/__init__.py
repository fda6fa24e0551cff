"""The window regime: a model that reads one window of T_obs samples (the paper's Transformer, the LSTM /
BiLSTM / TCN baselines) and tags or forecasts it.

What differs from a whole-trial model: stride-1 window batches (WindowDataModule), the paper's Noam schedule,
per-window test outputs and how they become per-trial labels, and the streaming adapter (the rolling window, a
TorchScript trace at batch 1). `WindowRegime` here is the generic part; recognition.py, prediction.py and
trajectory.py beside it each hold how one task's batch meets the window model: its loss, decoding, the
cascade's window forecasts, export and stream steps.
"""

from __future__ import annotations

import logging
from collections import deque

import torch
from torchmetrics.classification import MulticlassAccuracy

from surgformer import segmental
from surgformer.data.datamodule import WindowDataModule
from surgformer.errors import ConfigError
from surgformer.models import build_window_model
from surgformer.tasks.traced import Exportable, trace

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

    @classmethod
    def dims(cls, shape) -> tuple[int, int, int]:
        """Encoder, decoder and output widths."""
        raise NotImplementedError

    @classmethod
    def build_net(cls, shape):
        if shape.ensemble > 1:
            raise ConfigError(f"ensemble={shape.ensemble} needs a whole-trial model (model=mstcn, the default, or "
                              "another; docs/tasks.md): a window model is one network, set ensemble=1")
        d_enc, d_dec, d_out = cls.dims(shape)
        return build_window_model(shape.model, d_enc, d_dec, d_out, max(shape.spec.obs, shape.spec.pred, 1),
                                  aligned=cls.ALIGNED)

    def check_widths(self, d_enc: int, d_dec: int) -> None:
        """task.d_enc / d_dec (what head-count grids divide) must be what this model builds."""
        built = self.dims(self.shape)[:2]
        if built != (d_enc, d_dec):
            raise ConfigError(f"task.d_enc/d_dec = {d_enc}/{d_dec} but {self.NAME} builds {built}")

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
        d_dec = self.dims(self.shape)[1]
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
        trials, _ = segmental.whole_trials(self.test_outputs(), dm.seqs, self.FIRST_OUTPUT, self.background)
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
