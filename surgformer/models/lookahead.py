"""The latency dial between online and offline (`model.lookahead_s`): an online whole-trial model whose label for
frame t is its output at t + L samples, read from the frames up to t + L (frames near a trial's end: its last
output). L = 0 is the online model itself; `null` is the offline model (built by surgformer.models)."""

from __future__ import annotations

import torch
from torch import nn


class Lookahead(nn.Module):
    REGIME = "trial"

    def __init__(self, net: nn.Module, samples: int):
        super().__init__()
        self.net, self.samples = net, samples

    @property
    def causal(self) -> bool:
        return True

    def forward(self, x: torch.Tensor, mask: torch.Tensor):
        """Outputs [B,T,d_out] (or a list, one per stage) moved L samples earlier within each trial."""
        outs = self.net(x, mask)
        T = mask.shape[1]
        last = (mask.sum(1, keepdim=True) - 1).clamp(min=0)  # [B,1]
        idx = torch.minimum(torch.arange(T, device=mask.device)[None] + self.samples, last)  # [B,T]

        def shift(y):
            return y.gather(1, idx[..., None].expand_as(y))

        return [shift(y) for y in outs] if isinstance(outs, (list, tuple)) else shift(outs)

    def stream_state(self):
        return self.net.stream_state()

    def stream_step(self, x: torch.Tensor, state):
        """The output of this sample: the label of the sample L before it (the adapter says so)."""
        return self.net.stream_step(x, state)


__all__ = ["Lookahead"]
