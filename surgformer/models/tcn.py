"""Encoder-decoder temporal convolutional network (ED-TCN, Lea et al. 2016) as a baseline, with the
Transformer's call signature (see surgformer/models/lstm.py for aligned / not aligned outputs).

Each encoder level: Conv1d (kernel `kernel`, same padding) -> ReLU -> dropout -> max-pool 2; each decoder
level: nearest upsampling x2 -> Conv1d -> ReLU; the output is resized to the window length."""

from __future__ import annotations

import torch.nn.functional as F
from torch import nn

from surgformer.errors import ConfigError
from surgformer.models.lstm import SequenceHead


class TCN(SequenceHead):
    REGIME, KEYS = "window", ("channels", "levels", "kernel", "dropout")

    def __init__(self, d_enc: int, d_dec: int, d_out: int, steps: int, aligned: bool, channels: int = 64,
                 levels: int = 2, kernel: int = 9, dropout: float = 0.1):
        if kernel % 2 == 0 or levels < 1:
            raise ConfigError(f"model.kernel must be odd and model.levels >= 1, got {kernel}, {levels}")
        super().__init__(d_enc, d_dec, d_out, steps, aligned, channels)
        widths = [self.d_in] + [channels] * levels
        self.enc = nn.ModuleList(nn.Conv1d(a, b, kernel, padding=kernel // 2) for a, b in zip(widths, widths[1:]))
        self.dec = nn.ModuleList(nn.Conv1d(channels, channels, kernel, padding=kernel // 2) for _ in range(levels))
        self.drop = nn.Dropout(dropout)

    def forward(self, src, tgt=None):
        x = self.inputs(src, tgt).transpose(1, 2)  # [B,C,T]
        T = x.shape[-1]
        for conv in self.enc:
            x = F.max_pool1d(self.drop(F.relu(conv(x))), 2, ceil_mode=True)
        for conv in self.dec:
            x = F.relu(conv(F.interpolate(x, scale_factor=2, mode="nearest")))
        h = F.interpolate(x, size=T, mode="nearest").transpose(1, 2)  # back to one row per input step
        return self.outputs(h, h.mean(1))
