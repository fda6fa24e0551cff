"""The whole-trial regime: a model that reads the trial so far (online, causal) or the whole trial (offline) and
gives an output per frame (MS-TCN, the long-context Transformer, the trial LSTM).

What differs from a window model: padded and masked batches of whole trials (TrialDataModule), a constant
learning rate, per-trial test outputs scored on the window models' windows, 30 Hz labels, the cascade's
per-frame forecasts and the streaming adapter (the model's own state, one step a sample). `TrialRegime` here is
the generic part; recognition.py, prediction.py and trajectory.py beside it each hold how one task's inputs and
outputs meet a per-frame model: its loss, decoding, test outputs, cascade forecasts, export and stream steps.
"""

from __future__ import annotations

import numpy as np
import torch

from surgformer.data.datamodule import TrialDataModule
from surgformer.errors import ConfigError
from surgformer.models import build_trial_model, lookahead_samples
from surgformer.models.ensemble import Ensemble


class TrialRegime:
    """Mixed in before a task: the whole-trial model, its data, optimiser, kept outputs and streaming."""

    REGIME = "trial"
    REFINE = None  # what an MS-TCN refinement stage reads of the previous output: None (it), "softmax"

    @classmethod
    def trial_dims(cls, shape) -> tuple[int, int]:
        """Input and output width per frame."""
        raise NotImplementedError

    @classmethod
    def build_net(cls, shape):
        if cls.ONLINE_ONLY and lookahead_samples(shape.model, shape.hz) != 0:  # None: offline
            raise ConfigError(f"{cls.NAME} forecasts frames it has not seen: its whole-trial model must be "
                              "causal (model.causal=true, model.lookahead_s=0)")
        d_in, d_out = cls.trial_dims(shape)
        nets = [build_trial_model(shape.model, d_in, d_out, shape.hz, cls.REFINE) for _ in range(shape.ensemble)]
        return nets[0] if len(nets) == 1 else Ensemble(nets)

    @property
    def lookahead(self) -> int:
        """Samples each label comes late (model.lookahead_s; 0 online or offline)."""
        return lookahead_samples(self.model_cfg, self.hz) or 0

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
        return s.ends(n)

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


def pad(rows: list[np.ndarray], value: int) -> torch.Tensor:
    """Label arrays of different lengths -> [B, longest] int64, padded with `value`."""
    out = torch.full((len(rows), max(len(r) for r in rows)), value, dtype=torch.long)
    for j, r in enumerate(rows):
        out[j, : len(r)] = torch.from_numpy(np.asarray(r, dtype=np.int64))
    return out
