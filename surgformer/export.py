"""Export a trained task model to TorchScript: `python -m surgformer.export --ckpt PATH --out model.pt`.

The exported module takes normalised inputs, as the LightningModule does, and returns what its task outputs:
  gesture_recog  (k [B,T,38], start [B,16])                  -> logits [B,T,16] (autoregressive, unrolled)
  gesture_pred   (k [B,T,38], g_obs [B,T] int64)             -> logits [B,T_pred,16]
  traj_pred      (k, g_obs, p_obs [B,T,6], g_fut [B,T_pred]) -> future positions in mm [B,T_pred,6]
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

    def forward(self, k, *rest):
        m = self.m
        if m.NAME == "gesture_recog":  # greedy (beam search is for offline evaluation)
            return m.decode(k, rest[0]) if m.autoregressive else m.parallel_logits(k)
        if m.NAME == "gesture_pred":
            return m.forward_batch({"k": k, "g_obs": rest[0]})
        return m.to_mm(m.forward_batch({"k": k, "g_obs": rest[0], "p_obs": rest[1], "g_fut": rest[2]}))


def example_inputs(module: TaskModule, batch: int = 2) -> tuple:
    s, c = module.spec, module.n_classes
    k = torch.randn(batch, s.obs, module.n_feat)
    if module.NAME == "gesture_recog":
        return k, torch.rand(batch, c)
    g = torch.randint(0, c, (batch, s.obs))
    if module.NAME == "gesture_pred":
        return k, g
    return k, g, torch.randn(batch, s.obs, 6), torch.randint(0, c, (batch, s.pred))


def trace(module: TaskModule, batch: int = 2, optimize: bool = False) -> torch.jit.ScriptModule:
    """TorchScript of the task's forward (recognition: its autoregressive decoding, unrolled over T_obs).
    optimize: freeze the weights in and let TorchScript fold them (inference only; ~10% faster at batch 1)."""
    module._jit_is_scripting = True  # Lightning's switch that keeps trace from touching `.trainer`
    try:
        with torch.no_grad():
            traced = torch.jit.trace(Exportable(module), example_inputs(module, batch), check_trace=False)
    finally:
        module._jit_is_scripting = False
    return torch.jit.optimize_for_inference(torch.jit.freeze(traced.eval())) if optimize else traced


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
