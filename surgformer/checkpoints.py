"""Loading trained checkpoints safely: `torch.load(weights_only=True)`, so a file someone sent you cannot run
code, a clear message for a file that is not a usable checkpoint, and a record of the task and arm it was
trained for, checked before use."""

from __future__ import annotations

import json
import pickle
import zipfile
from pathlib import Path

import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from surgformer.errors import ConfigError
from surgformer.files import atomic_write
from surgformer.models import model_class
from surgformer.regimes import TASKS, make_module, module_class
from surgformer.tasks import TaskModule

RETIRED = {"remaining_weight": 0.0, "mode_loss": "nll", "model.dual_dilated": False}  # option: its only value now


class CheckpointError(ConfigError):
    """A checkpoint that cannot or must not be used here (exit 2, as any configuration error)."""


def read_checkpoint(path: str | Path) -> dict:
    """The checkpoint's contents, loaded with weights_only=True; one clear CheckpointError per kind of bad file:
    missing, empty, not a checkpoint, truncated or damaged, or holding objects other than tensors."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    size = path.stat().st_size
    if size == 0:
        raise CheckpointError(f"{path}: empty file (0 bytes), not a checkpoint: the run that wrote it was stopped "
                              "mid-write? Delete it (or resume from another .ckpt)")
    with open(path, "rb") as f:
        head = f.read(4)
    if head[:2] != b"PK" and head[:1] != b"\x80":
        raise CheckpointError(f"{path}: not a checkpoint (neither torch's zip format nor a pickle; {size} bytes)")
    if head[:2] == b"PK":
        try:
            with zipfile.ZipFile(path) as z:
                bad = z.testzip()
        except (zipfile.BadZipFile, OSError, EOFError):
            bad = "?"
        if bad is not None:
            raise CheckpointError(f"{path}: truncated or damaged checkpoint ({size} bytes): written only in part?")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        if "weights only" in str(e).lower():
            raise CheckpointError(f"{path}: refused: it holds objects other than tensors and plain data (read "
                                  "with weights_only=True, so nothing in it ran)") from None
        raise CheckpointError(f"{path}: not a checkpoint (unreadable pickle)") from None
    except (OSError, RuntimeError, EOFError, ValueError) as e:
        raise CheckpointError(f"{path}: truncated or damaged checkpoint: {str(e).splitlines()[0][:120]}") from None
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: not a checkpoint (it holds a {type(ckpt).__name__}, not a dict)")
    return ckpt


def check_checkpoint_file(path: str | Path) -> dict:
    """The checkpoint's contents; CheckpointError unless `path` is a readable Lightning checkpoint (checked before
    Lightning reads it: a plain torch file has no training state to resume)."""
    ckpt = read_checkpoint(path)
    missing = [k for k in ("state_dict", "pytorch-lightning_version", "hyper_parameters") if k not in ckpt]
    if missing:
        raise CheckpointError(f"{path}: not a Lightning checkpoint of a surgformer run (no {', '.join(missing)})")
    return ckpt


def load_module(path: str | Path, task: str | None = None, arm: str | None = None) -> TaskModule:
    """A trained task module from a checkpoint, loaded with weights_only=True (no code from the file runs)."""
    ckpt = read_checkpoint(path)
    meta = ckpt.get("surgformer")
    if not meta or meta.get("task") not in TASKS:
        raise CheckpointError(f"{path}: not a surgformer checkpoint (no task/arm record)")
    for what, want in (("task", task), ("arm", arm)):
        if want is not None and meta[what] != want:
            raise CheckpointError(f"{path} is a {meta['task']} checkpoint for the {meta['arm']} arm; "
                                  f"expected {what} {want}")
    hparams = dict(ckpt["hyper_parameters"])
    model = dict(hparams.get("model") or {})
    options = hparams.pop("options", None)
    if options is None:  # a checkpoint from before the options object: its options were flat hyperparameters
        options = {k: hparams.pop(k) for k in list(hparams) if k in module_class(meta["task"], model).OPTIONS.fields()}
    for key, default in RETIRED.items():  # options removed since: a checkpoint trained with one is refused
        value = (model if key.startswith("model.") else hparams).pop(key.removeprefix("model."), default)
        if value != default:
            raise CheckpointError(f"{path} was trained with {key}={value!r}, which this version no longer has "
                                  f"(retired: docs/results.md#tried-and-not-adopted)")
    # checkpoints from before models owned their keys carry the task's Transformer sizes for any model: drop them
    hparams["model"] = {k: v for k, v in model.items() if k == "name" or k in model_class(model).KEYS}
    hparams["table"] = meta.get("table")  # the map as trained on (gestures=auto: the names its label tables gave)
    module = make_module(meta["task"], options=options, **hparams)
    missing, unexpected = module.load_state_dict(ckpt["state_dict"], strict=False)
    # a checkpoint from before a buffer was added (e.g. the recogniser's transitions) loads; load_run refits it
    if unexpected or set(missing) - set(module.REFIT_STATE):
        raise CheckpointError(f"{path}: its weights do not fit a {meta['task']} model of its own settings "
                              f"(missing {sorted(missing)}, unexpected {sorted(unexpected)})")
    module.use_calibrated(meta.get("calibrated") or {})  # the test-time options its validation trials chose
    return module.eval()


def record_calibration(folder: Path, values: dict) -> None:
    """The test-time options a run chose on its validation trials, written into each of its checkpoints (the
    weights untouched), so whatever loads one (evaluate, stream, annotate, export) uses them."""
    for path in sorted(Path(folder).glob("*.ckpt")):
        ckpt = read_checkpoint(path)
        ckpt.setdefault("surgformer", {})["calibrated"] = values
        atomic_write(path, lambda tmp, ckpt=ckpt: torch.save(ckpt, tmp))


def trained_folder(run: str | Path) -> Path:
    """The folder holding a finished run's checkpoints: the run itself or, for a sweep job that reused an earlier
    identical job's result (metrics.json `reused_from`, no checkpoints of its own), that job's folder."""
    run = Path(run)
    src = Path(json.loads((run / "metrics.json").read_text()).get("reused_from", run))
    if not (src / "checkpoints").is_dir():
        raise CheckpointError(f"{run}: no checkpoints/ in {src}" + ("" if src == run else " (the run it reused)"))
    return src


def finished_runs(folder: str | Path) -> list[Path]:
    """Every finished run under a folder (a run, a sweep, a tree of sweeps): a trained one, or a reused copy
    of one whose original is elsewhere (a copy whose original is under the folder too is the same run: once)."""
    runs, originals = [], set()
    for m in sorted(Path(folder).glob("**/metrics.json")):
        try:
            rec = json.loads(m.read_text())
        except (OSError, ValueError):
            continue  # the sweep report lists a damaged record as a failed job
        if not isinstance(rec, dict) or "fold" not in rec or "evaluated_from" in rec:
            continue
        if "reused_from" in rec:
            runs.append(m.parent)
        elif (m.parent / "checkpoints").is_dir():
            runs.append(m.parent)
            originals.add(m.parent.resolve())
    return [r for r in runs if r.resolve() in originals or trained_folder(r).resolve() not in originals]


def load_run(run: str | Path):
    """A finished run folder: its trained module (the checkpoint it was tested with), its metrics.json record
    and its test data (the run's own data config, its fold). A reused job is loaded from the job it reused."""
    from omegaconf import OmegaConf

    run = trained_folder(run)
    rec = json.loads((run / "metrics.json").read_text())
    module = load_module(run / "checkpoints" / f"{rec.get('tested_checkpoint', 'last')}.ckpt", rec["task"])
    cfg = OmegaConf.to_container(OmegaConf.load(run / "config.yaml"), resolve=True)
    # the run's own split (validation trials included), so the normalisation fitted here is the run's
    dm = module.make_datamodule(cfg["cv"], rec.get("seed") or 0, **cfg["data"])
    dm.setup()
    for name, norm in (("feat", dm.feat_norm), ("pos", dm.pos_norm)):
        if not torch.allclose(getattr(module, f"{name}_mean"), torch.as_tensor(norm.mean), atol=1e-4):
            raise CheckpointError(f"{run}: its data ({cfg['data'].get('root') or 'synthetic'}) no longer gives the "
                                  f"normalisation the checkpoint was trained with (data changed?)")
    module.fit_to(dm)  # the same training split: what the module takes from it, refitted (older checkpoints lack some)
    return module, rec, dm


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint writer, writing to a temporary file renamed over the checkpoint once complete: a
    full disk or a kill mid-write leaves the previous last.ckpt whole and resumable."""

    def save_checkpoint(self, checkpoint, path, storage_options=None):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, lambda tmp: super(AtomicCheckpointIO, self).save_checkpoint(checkpoint, tmp,
                                                                                        storage_options))
