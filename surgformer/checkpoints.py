"""Loading trained checkpoints safely: `torch.load(weights_only=True)`, so a file someone sent you cannot run
code, and a record of the task and arm it was trained for, checked before use."""

from __future__ import annotations

import pickle
from pathlib import Path

import torch

from surgformer.tasks import TASKS, TaskModule


class CheckpointError(ValueError):
    """A checkpoint that cannot or must not be used here."""


def load_module(path: str | Path, task: str | None = None, arm: str | None = None) -> TaskModule:
    """A trained task module from a checkpoint, loaded with weights_only=True (no code from the file runs)."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise CheckpointError(f"{path}: refused, it holds objects other than tensors and plain data "
                              f"(loaded with weights_only=True): {str(e).splitlines()[0]}") from None
    except (OSError, RuntimeError, EOFError) as e:
        raise CheckpointError(f"{path}: not a readable checkpoint: {e}") from None
    meta = ckpt.get("surgformer") if isinstance(ckpt, dict) else None
    if not meta or meta.get("task") not in TASKS:
        raise CheckpointError(f"{path}: not a surgformer checkpoint (no task/arm record)")
    for what, want in (("task", task), ("arm", arm)):
        if want is not None and meta[what] != want:
            raise CheckpointError(f"{path} is a {meta['task']} checkpoint for the {meta['arm']} arm; "
                                  f"expected {what} {want}")
    module = TASKS[meta["task"]](**ckpt["hyper_parameters"])
    module.load_state_dict(ckpt["state_dict"])
    return module.eval()
