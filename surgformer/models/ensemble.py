"""K independently initialised copies of a whole-trial model trained side by side (`ensemble=K`): one output, the
task's combination of theirs (averaged frame posteriors, averaged forecasts; each task's file in
surgformer/regimes/trial/ says which). `member(i)` lets member i alone answer: each member is trained on its own
outputs and scored alone too."""

from __future__ import annotations

import math
from contextlib import contextmanager

import torch
from torch import nn


class Ensemble(nn.Module):
    REGIME = "trial"

    def __init__(self, members: list[nn.Module], combine):
        super().__init__()
        self.members = nn.ModuleList(members)
        self.combine = combine  # [member outputs [..., d_out]] -> one output [..., d_out]
        self.only: int | None = None

    def __len__(self) -> int:
        return len(self.members)

    @property
    def causal(self) -> bool:
        return self.members[0].causal

    @contextmanager
    def member(self, i: int):
        self.only = i
        try:
            yield self.members[i]
        finally:
            self.only = None

    def _join(self, outs: list):
        if isinstance(outs[0], (list, tuple)):  # one output per stage (MS-TCN): stage by stage
            return [self.combine(list(stage)) for stage in zip(*outs)]
        return self.combine(outs)

    def forward(self, *inputs):
        if self.only is not None:
            return self.members[self.only](*inputs)
        return self._join([m(*inputs) for m in self.members])

    def stream_state(self) -> list:
        return [m.stream_state() for m in self.members]

    def stream_step(self, x: torch.Tensor, state: list):
        """One sample through every member's own streaming state (work per frame: K members')."""
        if self.only is not None:
            return self.members[self.only].stream_step(x, state[self.only])
        return self._join([m.stream_step(x, s) for m, s in zip(self.members, state)])


def mean_posterior(outs: list[torch.Tensor]) -> torch.Tensor:
    """Logits of the members' averaged distribution: log mean softmax (a softmax of it is the average)."""
    return torch.logsumexp(torch.stack([o.log_softmax(-1) for o in outs]), 0) - math.log(len(outs))


def mean_output(outs: list[torch.Tensor]) -> torch.Tensor:
    return torch.stack(outs).mean(0)


__all__ = ["Ensemble", "mean_output", "mean_posterior"]
