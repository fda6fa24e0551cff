"""MS-TCN (Farha & Gall 2019) over whole trials: a prediction stage and refinement stages of dilated residual
convolutions; `causal=True` pads on the left only, so the output at frame t uses frames up to t (online).

forward(x [B,T,d_in], mask [B,T]) -> [stage outputs [B,T,d_out]], the last one the model's output. Each
refinement stage reads `refine(previous output)` (class probabilities for the gesture tasks). Features are
multiplied by the mask after every layer, so a padded trial gets exactly the outputs it gets alone.

Streaming (`stream_state` / `stream_step`): each dilated layer keeps a circular buffer of its last 2*dilation+1 inputs,
so one frame costs the same whatever the trial's length, and equals the causal offline output.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from surgformer.errors import ConfigError


class DilatedResidual(nn.Module):
    def __init__(self, dilation: int, width: int, dropout: float, causal: bool, kernel: int = 3):
        super().__init__()
        self.dilation, self.causal, self.kernel = dilation, causal, kernel
        self.conv = nn.Conv1d(width, width, kernel, dilation=dilation)
        self.mix = nn.Conv1d(width, width, 1)
        self.drop = nn.Dropout(dropout)

    @property
    def reach(self) -> int:
        """Frames of history (causal) or of each side (offline) one layer adds."""
        return (self.kernel - 1) * self.dilation

    def forward(self, x, mask):  # x [B,W,T], mask [B,1,T]
        pad = (self.reach, 0) if self.causal else (self.reach // 2, self.reach - self.reach // 2)
        h = self.mix(F.relu(self.conv(F.pad(x, pad))))
        return (x + self.drop(h)) * mask

    def step(self, x, ring: list):  # x [1,W]; ring: a circular buffer of this layer's last reach+1 inputs
        if not ring:  # [buffer [reach+1, W] of zeros (the left padding), frames seen, the weight over all taps]
            w = self.conv.weight.permute(0, 2, 1).reshape(self.conv.out_channels, -1)  # [out, k*in]
            ring += [x.new_zeros(self.reach + 1, x.shape[-1]), 0, w]
        buf, n, w = ring
        buf[n % len(buf)] = x[0]
        ring[1] = n + 1
        # the inputs k-1-j dilations ago, j = 0..k-1, oldest first, as the convolution's taps
        idx = [(n - (self.kernel - 1 - j) * self.dilation) % len(buf) for j in range(self.kernel)]
        h = F.linear(buf[idx].reshape(1, -1), w, self.conv.bias)
        return x + F.linear(F.relu(h), self.mix.weight[..., 0], self.mix.bias)


class Stage(nn.Module):
    def __init__(self, d_in: int, d_out: int, width: int, layers: int, dropout: float, causal: bool):
        super().__init__()
        self.inp = nn.Conv1d(d_in, width, 1)
        self.layers = nn.ModuleList(DilatedResidual(2**i, width, dropout, causal) for i in range(layers))
        self.out = nn.Conv1d(width, d_out, 1)

    def forward(self, x, mask):  # x [B,d_in,T]
        h = self.inp(x) * mask
        for layer in self.layers:
            h = layer(h, mask)
        return self.out(h) * mask


class MSTCN(nn.Module):
    """stages: 1 prediction stage + (stages - 1) refinement stages; layers per stage, width feature maps."""

    REGIME, KEYS = "trial", ("causal", "lookahead_s", "stages", "layers", "width", "dropout")

    def __init__(self, d_in: int, d_out: int, refine=None, stages: int = 4, layers: int = 10, width: int = 64,
                 dropout: float = 0.5, causal: bool = True):
        super().__init__()
        if stages < 1 or layers < 1 or width < 1:
            raise ConfigError(f"model.stages, model.layers and model.width must be >= 1, got {stages}, {layers}, "
                              f"{width}")
        self.causal, self.refine = causal, refine or (lambda y: y)
        self.stages = nn.ModuleList(Stage(d_in if s == 0 else d_out, d_out, width, layers, dropout, causal)
                                    for s in range(stages))

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> list[torch.Tensor]:
        m = mask[:, None, :].to(x.dtype)
        y = self.stages[0](x.transpose(1, 2) * m, m)
        outs = [y]
        for stage in self.stages[1:]:
            y = stage(self.refine(y.transpose(1, 2)).transpose(1, 2) * m, m)
            outs.append(y)
        return [o.transpose(1, 2) for o in outs]

    # -- streaming (causal only): one frame [1,d_in] -> [1,d_out]
    def stream_state(self) -> list:
        return [[[] for _ in s.layers] for s in self.stages]

    def stream_step(self, x: torch.Tensor, state: list) -> torch.Tensor:
        if not self.causal:
            raise ConfigError("streaming needs a causal (online) model: model.causal=true")
        y = x
        for s, (stage, rings) in enumerate(zip(self.stages, state)):
            h = F.linear(y if s == 0 else self.refine(y), stage.inp.weight[..., 0], stage.inp.bias)
            for layer, ring in zip(stage.layers, rings):
                h = layer.step(h, ring)
            y = F.linear(h, stage.out.weight[..., 0], stage.out.bias)
        return y
