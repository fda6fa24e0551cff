"""Forward and bidirectional LSTM baselines (DiPietro et al. 2016) with the Transformer's call signature.

forward(src [B,T,d_enc], tgt [B,T,d_dec]) -> [B,steps,d_out], so every task, metric and report works unchanged:
  aligned (recognition)  one output per input step, from the kinematics alone (tgt, the shifted labels, is
                         never read: a tagger must not see the labels it outputs);
  not aligned (prediction) the window [src, tgt] (kinematics and the known current gestures) is read and the
                         last state predicts all `steps` future outputs through one Linear.
"""

from __future__ import annotations

import torch
from torch import nn

from surgformer.errors import ConfigError


class SequenceHead(nn.Module):
    """What the LSTM and TCN baselines share: which inputs they read and how outputs come out."""

    def __init__(self, d_enc: int, d_dec: int, d_out: int, steps: int, aligned: bool, width: int):
        super().__init__()
        self.aligned, self.steps, self.d_out = aligned, steps, d_out
        self.d_in = d_enc if aligned else d_enc + d_dec
        self.head = nn.Linear(width, d_out if aligned else steps * d_out)

    def inputs(self, src, tgt):
        return src if self.aligned else torch.cat([src, tgt], -1)

    def outputs(self, h, last):
        """h [B,T,width] per step; last [B,width] the summary of the whole window."""
        return self.head(h) if self.aligned else self.head(last).unflatten(-1, (self.steps, self.d_out))


class LSTMNet(SequenceHead):
    REGIME, KEYS = "window", ("hidden", "layers", "dropout")

    def __init__(self, d_enc: int, d_dec: int, d_out: int, steps: int, aligned: bool, hidden: int = 64,
                 layers: int = 1, dropout: float = 0.1, bidirectional: bool = False):
        if hidden < 1 or layers < 1:
            raise ConfigError(f"model.hidden and model.layers must be >= 1, got {hidden}, {layers}")
        super().__init__(d_enc, d_dec, d_out, steps, aligned, hidden * (2 if bidirectional else 1))
        self.lstm = nn.LSTM(self.d_in, hidden, layers, batch_first=True, bidirectional=bidirectional,
                            dropout=dropout if layers > 1 else 0.0)
        self.drop = nn.Dropout(dropout)

    def forward(self, src, tgt=None):
        h, (hn, _) = self.lstm(self.inputs(src, tgt))
        # the window's summary: the last layer's final state (both directions when bidirectional)
        last = torch.cat([hn[-2], hn[-1]], -1) if self.lstm.bidirectional else hn[-1]
        return self.outputs(self.drop(h), self.drop(last))


class TrialLSTM(nn.Module):
    """An LSTM over the whole trial (DiPietro et al. 2016): forward (causal: the output at t reads frames up to
    t; streams with its recurrent state) or bidirectional (causal=false: offline). Padded batches are packed, so
    each trial's outputs are its own. forward(x [B,T,d_in], mask [B,T]) -> [out [B,T,d_out]]."""

    REGIME, KEYS = "trial", ("causal", "lookahead_s", "hidden", "layers", "dropout")

    def __init__(self, d_in: int, d_out: int, refine=None, hidden: int = 128, layers: int = 1, dropout: float = 0.3,
                 causal: bool = True):
        super().__init__()
        if hidden < 1 or layers < 1:
            raise ConfigError(f"model.hidden and model.layers must be >= 1, got {hidden}, {layers}")
        self.causal = causal
        self.lstm = nn.LSTM(d_in, hidden, layers, batch_first=True, bidirectional=not causal,
                            dropout=dropout if layers > 1 else 0.0)
        self.drop = nn.Dropout(dropout)
        self.out = nn.Linear(hidden * (1 if causal else 2), d_out)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> list[torch.Tensor]:
        lengths = mask.sum(1).cpu()
        packed = nn.utils.rnn.pack_padded_sequence(x, lengths, batch_first=True, enforce_sorted=False)
        h, _ = self.lstm(packed)
        h, _ = nn.utils.rnn.pad_packed_sequence(h, batch_first=True, total_length=x.shape[1])
        return [self.out(self.drop(h))]

    def stream_state(self) -> list:
        if not self.causal:
            raise ConfigError("streaming needs a causal (online) model: model.causal=true")
        return [None]

    def stream_step(self, x: torch.Tensor, state: list) -> torch.Tensor:
        h, state[0] = self.lstm(x[:, None], state[0])
        return self.out(h[:, 0])
