"""Export a trained task model to TorchScript: `python -m surgformer.export --ckpt PATH --out model.pt`.

The exported module takes normalised inputs, as the LightningModule does, and returns what its task outputs
(each task's `export_forward` says which: recognition logits, prediction logits, future positions in mm).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from torch import nn

from surgformer.checkpoints import load_module
from surgformer.tasks import TaskModule


class Exportable(nn.Module):
    def __init__(self, module: TaskModule):
        super().__init__()
        self.m = module.eval()

    def forward(self, *inputs):
        return self.m.export_forward(*inputs)


def example_inputs(module: TaskModule, batch: int = 2) -> tuple:
    return module.export_inputs(batch)


def trace(module: TaskModule, batch: int = 2, optimize: bool = False) -> torch.jit.ScriptModule:
    """TorchScript of the task's forward (recognition: its autoregressive decoding, unrolled over T_obs).
    optimize: freeze the weights in and let TorchScript fold them (inference only; ~10% faster at batch 1)."""
    import warnings

    module._jit_is_scripting = True  # Lightning's switch that keeps trace from touching `.trainer`
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*optimize_for_inference.*is deprecated.*")
            traced = torch.jit.trace(Exportable(module), example_inputs(module, batch), check_trace=False)
            if optimize:
                traced = torch.jit.optimize_for_inference(torch.jit.freeze(traced.eval()))
    finally:
        module._jit_is_scripting = False
    return traced


def export_torchscript(module: TaskModule, path: str | Path) -> torch.jit.ScriptModule:
    traced = trace(module)
    traced.save(str(path))
    return traced


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m surgformer.export", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", required=True)
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    export_torchscript(load_module(a.ckpt), a.out)
    print(f"written {a.out}")


if __name__ == "__main__":
    main()
