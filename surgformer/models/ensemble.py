"""K independently initialised copies of a whole-trial model trained side by side (`ensemble=K`): one output, the
task's combination of theirs (averaged frame posteriors, averaged forecasts; each task's file in
surgformer/regimes/trial/ says which).

Where the model can (MS-TCN: `MSTCN.stack`, grouped convolutions) the K members are one network: one call per
layer for all of them, in training, testing and streaming. Other models keep K modules side by side. Either way:
  forward(x, mask)           the combined output (`member(i)`: member i's alone, as if trained alone)
  each(): forward(x, mask)   x [K*B,...] (member k reads rows [k*B, (k+1)*B)) -> each member's outputs, stacked the
                             same way: one training pass in which each member learns from its own outputs only
Checkpoints of ensembles kept side by side (`members.<k>.<key>`) load into a stacked one (converted on load)."""

from __future__ import annotations

import math
import re
from contextlib import contextmanager

import torch
from torch import nn

from surgformer.models.lookahead import Lookahead
from surgformer.models.mstcn import MSTCN


def _stacked(members: list[nn.Module]) -> nn.Module | None:
    """The members as one network of K, or None where the model cannot stack."""
    inner = [m.net if isinstance(m, Lookahead) else m for m in members]
    if not all(type(m) is MSTCN for m in inner):
        return None
    net = MSTCN.stack(inner)
    return Lookahead(net, members[0].samples) if isinstance(members[0], Lookahead) else net


class Ensemble(nn.Module):
    REGIME = "trial"

    def __init__(self, members: list[nn.Module], combine=None):
        super().__init__()
        self.k = len(members)
        self.stack = _stacked(members)
        self.members = nn.ModuleList(members) if self.stack is None else None
        self.combine = combine  # [member outputs [..., d_out]] -> one output [..., d_out]; the task sets it
        self.only: int | None = None
        self.separate = False
        self._register_load_state_dict_pre_hook(self._convert)

    def __len__(self) -> int:
        return self.k

    @property
    def causal(self) -> bool:
        return (self.stack if self.stack is not None else self.members[0]).causal

    @contextmanager
    def member(self, i: int):
        """Member i answers alone."""
        self.only = i
        try:
            yield
        finally:
            self.only = None

    @contextmanager
    def each(self):
        """forward() takes K blocks of rows, one per member, and gives back each member's outputs the same way."""
        self.separate = True
        try:
            yield
        finally:
            self.separate = False

    def _outputs(self, x: torch.Tensor, mask: torch.Tensor, shared: bool) -> list:
        """Per member outputs: a list (per stage, or one) of [K, B, T, d_out]. shared: every member reads x
        [B,T,d]; else x is [K*B,T,d], member k's rows block k."""
        K = self.k
        if self.stack is not None:
            if shared:
                x = x.repeat(1, 1, K)
            else:  # [K*B,T,d] -> [B,T,K*d]: member k's input columns
                x = x.view(K, -1, *x.shape[1:]).permute(1, 2, 0, 3).flatten(2)
                mask = mask[: len(x)]
            outs = self.stack(x, mask)
            listed = isinstance(outs, (list, tuple))
            outs = [self._by_member(y) for y in (outs if listed else [outs])]
        else:
            xs = [x] * K if shared else x.chunk(K)
            masks = [mask] * K if shared else mask.chunk(K)
            per = [m(xi, mi) for m, xi, mi in zip(self.members, xs, masks)]
            listed = isinstance(per[0], (list, tuple))
            outs = [torch.stack(stage) for stage in zip(*per)] if listed else [torch.stack(per)]
        return outs if listed else outs[0]

    def _join(self, outs):
        """[K, ...] per stage -> what one model gives: member `only`'s, or the combination."""
        def one(y):
            return y[self.only] if self.only is not None else self.combine(list(y.unbind(0)))
        return [one(y) for y in outs] if isinstance(outs, list) else one(outs)

    def forward(self, x: torch.Tensor, mask: torch.Tensor):
        if self.separate:
            outs = self._outputs(x, mask, shared=False)
            return ([y.flatten(0, 1) for y in outs] if isinstance(outs, list) else outs.flatten(0, 1))
        return self._join(self._outputs(x, mask, shared=True))

    def _by_member(self, y: torch.Tensor) -> torch.Tensor:
        """A stacked network's output [..., K*d_out] (member k's columns block k) -> [K, ..., d_out]."""
        return y.unflatten(-1, (self.k, -1)).movedim(-2, 0)

    def join_columns(self, y: torch.Tensor) -> torch.Tensor:
        """A stacked network's output [..., K*d_out] -> what one model gives (member `only`'s, or combined)."""
        return self._join(self._by_member(y))

    def stream_state(self) -> list:
        return self.stack.stream_state() if self.stack is not None else [m.stream_state() for m in self.members]

    def stream_step(self, x: torch.Tensor, state: list):
        """One sample through every member (stacked: one call for all of them)."""
        if self.stack is not None:
            return self.join_columns(self.stack.stream_step(x, state))
        return self._join(torch.stack([m.stream_step(x, s) for m, s in zip(self.members, state)]))

    # -- one member's weights from a single model's state dict (tests: members given the same weights)
    def load_member(self, i: int, state: dict) -> None:
        if self.stack is None:
            self.members[i].load_state_dict(state)
            return
        with torch.no_grad():
            for k, v in self.stack.state_dict().items():
                v.chunk(self.k)[i].copy_(state[k])

    def _convert(self, state, prefix, *args):
        """members.<k>.<key> (K modules side by side) -> stack.<key> (one stacked network), where stacked."""
        if self.stack is None:
            return
        pattern = re.compile(re.escape(prefix) + r"members\.(\d+)\.(.+)")
        found = {}
        for key in [k for k in state if pattern.fullmatch(k)]:
            i, rest = pattern.fullmatch(key).groups()
            found.setdefault(rest, {})[int(i)] = state.pop(key)
        for rest, parts in found.items():
            state[prefix + "stack." + rest] = torch.cat([parts[i] for i in sorted(parts)])


def mean_posterior(outs: list[torch.Tensor]) -> torch.Tensor:
    """Logits of the members' averaged distribution: log mean softmax (a softmax of it is the average)."""
    return torch.logsumexp(torch.stack([o.log_softmax(-1) for o in outs]), 0) - math.log(len(outs))


def mean_output(outs: list[torch.Tensor]) -> torch.Tensor:
    return torch.stack(outs).mean(0)


__all__ = ["Ensemble", "mean_output", "mean_posterior"]
