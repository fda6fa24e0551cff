"""Export a trained task model to TorchScript: `python -m surgformer.export --ckpt PATH --out model.pt`.

The exported module takes normalised inputs, as the LightningModule does, and returns what its task outputs
(each task's `export_forward` says which: recognition logits, prediction logits, future positions in mm).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from surgformer.checkpoints import load_module
from surgformer.config import run_cli
from surgformer.errors import ConfigError
from surgformer.tasks.base import Exportable, TaskModule, trace


def example_inputs(module: TaskModule, batch: int = 2) -> tuple:
    return module.export_inputs(batch)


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
    out = Path(a.out)
    blocked = next((d for d in out.parents if d.exists() and not d.is_dir()), None)
    if blocked is not None or out.is_dir():
        raise ConfigError(f"--out {out}: " + (f"{blocked} is a file, not a folder" if blocked else "a folder; name "
                                              "the file to write (e.g. model.pt)"))
    module = load_module(a.ckpt)
    out.parent.mkdir(parents=True, exist_ok=True)
    export_torchscript(module, out)
    print(f"written {out}")


__all__ = ["Exportable", "example_inputs", "export_torchscript", "trace"]


if __name__ == "__main__":
    sys.exit(run_cli(main))
