"""A task module's export forward as a plain module, and its TorchScript trace (streaming, export)."""

from __future__ import annotations

import warnings

import torch
from torch import nn


class Exportable(nn.Module):
    """A task module's export_forward as a plain module (what TorchScript traces)."""

    def __init__(self, module):
        super().__init__()
        self.m = module.eval()

    def forward(self, *inputs):
        return self.m.export_forward(*inputs)


def trace(module, batch: int = 2, optimize: bool = False) -> torch.jit.ScriptModule:
    """TorchScript of the task's forward (recognition: its autoregressive decoding, unrolled over T_obs).
    optimize: freeze the weights in and let TorchScript fold them (inference only; ~10% faster at batch 1)."""
    module._jit_is_scripting = True  # Lightning's switch that keeps trace from touching `.trainer`
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*optimize_for_inference.*is deprecated.*")
            traced = torch.jit.trace(Exportable(module), module.export_inputs(batch), check_trace=False)
            if optimize:
                traced = torch.jit.optimize_for_inference(torch.jit.freeze(traced.eval()))
    finally:
        module._jit_is_scripting = False
    return traced
