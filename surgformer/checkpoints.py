"""Loading trained checkpoints safely: `torch.load(weights_only=True)`, so a file someone sent you cannot run
code, and a record of the task and arm it was trained for, checked before use."""

from __future__ import annotations

import json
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


def load_run(run: str | Path):
    """A finished run folder: its trained module (the checkpoint it was tested with), its metrics.json record
    and its test data (the run's own data config, its fold)."""
    from omegaconf import OmegaConf

    from surgformer.data.datamodule import WindowDataModule

    run = Path(run)
    rec = json.loads((run / "metrics.json").read_text())
    module = load_module(run / "checkpoints" / f"{rec.get('tested_checkpoint', 'last')}.ckpt", rec["task"])
    cfg = OmegaConf.to_container(OmegaConf.load(run / "config.yaml"), resolve=True)
    # the run's own split (validation trials included), so the normalisation fitted here is the run's
    dm = WindowDataModule(module.spec, cv=cfg["cv"], seed=rec.get("seed") or 0, **cfg["data"])
    dm.setup()
    for name, norm in (("feat", dm.feat_norm), ("pos", dm.pos_norm)):
        if not torch.allclose(getattr(module, f"{name}_mean"), torch.as_tensor(norm.mean), atol=1e-4):
            raise CheckpointError(f"{run}: its data ({cfg['data'].get('root') or 'synthetic'}) no longer gives the "
                                  f"normalisation the checkpoint was trained with (data changed?)")
    return module, rec, dm
