"""`train(cfg)`: one run from a composed Hydra config (build, fit, test, record); returns the metric that
sweeps optimise. Sweep bookkeeping (re-runs, failed jobs, DDP) is surgformer/sweep.py."""

from __future__ import annotations

import json
import logging
import math
import random
import sys
import time
import warnings
from pathlib import Path

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint
from lightning.pytorch.loggers import TensorBoardLogger
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig, OmegaConf

from surgformer.calibrate import calibrate
from surgformer.checkpoints import AtomicCheckpointIO, check_checkpoint_file, read_checkpoint, record_calibration
from surgformer.config import check_config, check_types, reuse_key, task_options
from surgformer.data.datamodule import input_width
from surgformer.errors import ConfigError
from surgformer.files import atomic_write_text
from surgformer.folders import FolderInUse, accept_hydra, is_rank_zero, run_folder
from surgformer.models.ensemble import Ensemble
from surgformer.regimes import make_module

log = logging.getLogger("surgformer")
EXIT_INTERRUPTED = 143


def _quiet_lightning() -> None:
    """Drop the console messages that say nothing about the run, each by its own text: Lightning's litlogger
    advertisement, its lines about accelerators it does not use (one per job of a sweep), torch's deprecation of
    the LeafSpec that Lightning's _pytree builds, and the notice that an epoch of few batches (whole trials) is
    shorter than the logging interval. Every other warning stays."""

    class NoTip(logging.Filter):
        def filter(self, record):
            msg = str(record.msg)
            unused = msg.startswith(("GPU available", "TPU available", "HPU available")) and (
                "used: False" in msg or "using: 0" in msg)  # an accelerator that is used is still said
            return not (msg.startswith(("💡 Tip", "`Trainer.fit` stopped: `max_epochs")) or unused)

    logging.getLogger("lightning.pytorch.utilities.rank_zero").addFilter(NoTip())
    warnings.filterwarnings("ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated")
    warnings.filterwarnings("ignore", message=r"Total length of `list` across ranks is zero")  # no validation trials
    warnings.filterwarnings("ignore", message=r"The number of training batches \(\d+\) is smaller than the logging "
                                              r"interval")


_quiet_lightning()  # 128 + SIGTERM, what a shell reports for a process stopped by SIGTERM


class Interrupted(SystemExit):
    """The run was stopped (SIGTERM: a scheduler's preemption or `kill`) before it finished."""

    def __init__(self, message: str):
        super().__init__(EXIT_INTERRUPTED)
        self.message = message

    def __str__(self) -> str:
        return self.message


def build(cfg: DictConfig, seed: int):
    """The task's LightningModule for the configured model's regime (checked first: an unknown model key or a
    bad head count fails before any data is read) and its data module, set up, with what the module takes
    from the training split copied in."""
    module = configured_module(cfg, seed)
    check_config(cfg)  # the model's own checks came first (its keys, head counts); none of these reads data
    module.check_widths(cfg.task.d_enc, cfg.task.d_dec)
    data = OmegaConf.to_container(cfg.data, resolve=True)
    dm = module.make_datamodule(OmegaConf.to_container(cfg.cv, resolve=True), seed, **data)
    dm.setup()
    module.fit_to(dm)
    return module, dm


def configured_module(cfg: DictConfig, seed: int):
    """The task's LightningModule as cfg configures it (task, model, ensemble, options), before any data."""
    data = OmegaConf.to_container(cfg.data, resolve=True)
    return make_module(cfg.task.name, model=OmegaConf.to_container(cfg.model, resolve=True),
                       optim=OmegaConf.to_container(cfg.optim, resolve=True), hz=data["hz"], t_obs=data["t_obs"],
                       t_pred=data["t_pred"], seed=seed, arm=data["arm"], features=data.get("features", "group"),
                       bodies=data.get("bodies"), track=data.get("track"), ensemble=cfg.get("ensemble", 1),
                       table=data.get("table") if data.get("source") == "table" else None,
                       n_feat=input_width(data),
                       options=task_options(cfg))


def data_identity(cfg: DictConfig, fingerprint: str | None = None) -> dict:
    """What a run learns from, besides its settings: the data (where, which task, pooled tasks, its content
    fingerprint: `fingerprint` where the caller has hashed it already) and the split (cross-validation, fold,
    validation share)."""
    from surgformer.config import data_fingerprint

    d = cfg.data
    return {"task": d.task, "source": d.get("source", "synthetic"),
            "root": str(Path(d.root).expanduser().resolve()) if d.get("root") else None,
            "pool": OmegaConf.to_container(d.pool) if OmegaConf.is_config(d.get("pool")) else d.get("pool"),
            "fingerprint": fingerprint or data_fingerprint(d), "cv": cfg.cv.name, "fold": str(cfg.cv.get("fold")),
            "val_frac": cfg.cv.get("val_frac")}


FIRST = ("task", "data.task", "data.root", "data.source", "data.pool", "data.fingerprint", "data.cv", "data.fold",
         "data.val_frac", "model.name")  # a resume names the difference that matters most first


def _resume_path(found: tuple[Path, dict] | None, module, identity: dict) -> str | None:
    """The checkpoint to resume from (`_checkpoint_file`'s, read once), refused (one line, exit 2) unless it is of
    this very configuration and data: another task, data folder, data content, split, arm, rate, feature set or
    model would be recorded as a clean run of this one."""
    if found is None:
        return None
    path, ckpt = found
    meta = ckpt.get("surgformer") or {}
    theirs = _flat({"task": meta.get("task"), "data": meta.get("data") or {}, **ckpt.get("hyper_parameters", {})})
    ours = _flat({"task": module.NAME, "data": identity if "data" in meta else {}, **module.hparams})

    def text(v):
        return json.dumps(v, sort_keys=True, default=str)

    differ = sorted((k for k in set(theirs) | set(ours) if k.split(".")[0] not in RESUMABLE
                     and text(theirs.get(k)) != text(ours.get(k))),
                    key=lambda k: (FIRST.index(k) if k in FIRST else len(FIRST), k))
    if differ:
        shown = ", ".join(f"{k}: {theirs.get(k)!r} there, {ours.get(k)!r} here" for k in differ[:3])
        raise ConfigError(f"ckpt_path={path} was trained with other settings ({shown}): resume with the run's own "
                          "overrides, or train anew in another folder")
    return str(path)


def _checkpoint_file(ckpt_path: str, ckpt_dir: Path) -> tuple[Path, dict]:
    path = ckpt_dir / "last.ckpt" if ckpt_path == "last" else Path(ckpt_path)
    if not path.is_file():
        raise ConfigError(f"ckpt_path={ckpt_path}: no checkpoint at {path} (to resume a run, pass its folder as "
                          "hydra.run.dir=<run dir> together with ckpt_path=last)")
    return path, check_checkpoint_file(path)


RESUMABLE = ("optim",)  # what may change on resume (a lower learning rate for the rest of the epochs)


def _callbacks_and_loggers(cfg: DictConfig, has_val: bool):
    callbacks = [instantiate(c) for c in (cfg.get("callbacks") or {}).values() if c is not None]
    if not has_val:  # no validation trials (cv.val_frac=0): nothing to be best by
        callbacks = [c for c in callbacks if not (isinstance(c, ModelCheckpoint) and c.monitor)]
    loggers = [instantiate(lg) for lg in (cfg.get("logger") or {}).values() if lg is not None]
    if not loggers:  # logger=none: a learning-rate monitor has nowhere to write
        callbacks = [c for c in callbacks if not isinstance(c, LearningRateMonitor)]
    return callbacks, loggers


def train(cfg: DictConfig, console: bool = True, fingerprint: str | None = None) -> float:
    """One run; `console=False` (a sweep's job) leaves the closing headline to the sweep's progress line."""
    t0 = time.time()
    metric_name = cfg.get("optimized_metric")
    if not metric_name:
        raise ConfigError("optimized_metric is not set: name the test metric that train() returns")
    check_types(cfg)  # before anything is built or written: `model.causal=no` is an error, not a true string
    with run_folder(Path(cfg.paths.output_dir), cfg.get("ckpt_path") is not None) as out:
        return _train(cfg, out, t0, metric_name, console, fingerprint)


def _train(cfg: DictConfig, out: Path, t0: float, metric_name: str, console: bool,
           fingerprint: str | None = None) -> float:
    """One run's steps in the order they must happen: seed, checkpoint check, build, fit, test, analyse, record.
    Kept whole: the steps share the trainer, module, data module and the record they fill."""
    seed = cfg.seed if cfg.seed is not None else random.randrange(2**31)  # None = random, 0 is a seed
    L.seed_everything(seed, workers=True, verbose=False)
    # a missing, damaged or foreign checkpoint is refused before anything is read or written
    found = _checkpoint_file(cfg.ckpt_path, out / "checkpoints") if cfg.get("ckpt_path") is not None else None
    identity = data_identity(cfg, fingerprint)
    resume = None
    if found is not None:
        with torch.random.fork_rng():  # the module built to compare with leaves the run's initialisation as it was
            resume = _resume_path(found, configured_module(cfg, seed), identity)
    if is_rank_zero():  # every check that can refuse the run has passed: now its records are written
        accept_hydra(out)
        OmegaConf.save(cfg, out / "config.yaml", resolve=True)
    module, dm = build(cfg, seed)
    module.data_identity = identity  # kept in every checkpoint: what a resume must read again
    data_issues = [str(i) for i in dm.data.issues if i.action != "note"]
    fixed = {a: len({i.path for i in dm.data.issues if i.action == a}) for a in ("repaired", "skipped")}
    if data_issues:
        how = f"--table {out / 'config.yaml'}" if cfg.data.source == "table" else f"--task {dm.task}"
        log.warning("data: %d files repaired, %d skipped: see metrics.json (data_issues) or python -m "
                    "surgformer.data %s %s", fixed["repaired"], fixed["skipped"], dm.root or "synthetic", how)
    log.info("%s on %s (%s, %d Hz): %s; %s", cfg.task.name, dm.where, dm.inputs, dm.hz,
             dm.description, ", ".join(f"{k} {v}" for k, v in dm.sizes.items()))
    has_val = dm.sizes["val"] > 0
    callbacks, loggers = _callbacks_and_loggers(cfg, has_val)
    checkpoint = next((c for c in callbacks if isinstance(c, ModelCheckpoint) and c.monitor), None)  # best.ckpt
    trainer_cfg = OmegaConf.to_container(cfg.trainer, resolve=True)
    if dm.reload_each_epoch:  # pooled pre-training then fine-tuning: the training set changes at an epoch
        trainer_cfg["reload_dataloaders_every_n_epochs"] = 1
    if trainer_cfg.get("enable_progress_bar") is None:  # auto: a bar on a terminal, one line an epoch in a file
        trainer_cfg["enable_progress_bar"] = sys.stderr.isatty()
    trainer = instantiate(trainer_cfg, logger=loggers or False, callbacks=callbacks, default_root_dir=str(out),
                          plugins=[AtomicCheckpointIO()])
    if cfg.test_ckpt == "best" and not has_val:
        log.warning("test_ckpt=best: this run has no validation trials (cv.val_frac=0), so nothing is best by "
                    "them: the last epoch's weights are tested")
    try:  # Lightning turns SIGTERM (a scheduler's preemption, `kill`) into an exit that reads as success
        trainer.fit(module, datamodule=dm, ckpt_path=resume)
        if trainer.global_step == 0:
            raise ConfigError("the run trained no step (trainer.max_epochs / limit_train_batches / an empty "
                              "training split): nothing to record")
        use_best = cfg.test_ckpt == "best" and has_val and checkpoint is not None and checkpoint.best_model_path
        val = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")}
        if use_best:
            val[cfg.task.monitor] = float(checkpoint.best_model_score)
        members, calibration = None, {}
        if dm.has_test:
            if use_best:  # the weights tested are the ones calibrated
                module.load_state_dict(read_checkpoint(checkpoint.best_model_path)["state_dict"])
            calibration = calibrate(module, dm)
            if module.calibrated:
                record_calibration(out / "checkpoints", module.calibrated)
            trainer.test(module, datamodule=dm, verbose=False)
            members = score_members(module, lambda: tested(trainer, module, dm))
    except SIGTERMException:
        raise Interrupted(f"stopped by SIGTERM in epoch {trainer.current_epoch + 1} of {trainer.max_epochs}: no "
                          f"result recorded; resume with the same overrides plus hydra.run.dir={out} "
                          "ckpt_path=last") from None

    if not dm.has_test:  # a final model: its validation trials are all it can be scored on
        metrics, metric_name = dict(val), cfg.task.monitor
    else:
        metrics = {**module.final_test_metrics, **module.baselines(dm)}
    if metric_name not in metrics and dm.has_test:
        raise ConfigError(f"optimized_metric={metric_name!r} is not a test metric of {cfg.task.name}; "
                          f"available: {sorted(k for k in metrics if k.startswith('test/'))}")
    if not trainer.is_global_zero:
        return metrics.get(metric_name, math.nan)
    extra, figures = analyse(module, dm, out) if dm.has_test else ({}, {})
    metrics.update(extra)
    for lg in loggers:
        if isinstance(lg, TensorBoardLogger):
            for tag, image in figures.items():
                lg.experiment.add_image(tag, image, dataformats="HWC")
            lg.log_hyperparams(_flat(OmegaConf.to_container(cfg, resolve=True)),
                               {k: v for k, v in metrics.items() if k.startswith("test/")})
            lg.experiment.flush()  # on disk when train() returns, not when the writer's thread gets to it
        else:
            lg.log_hyperparams(_flat(OmegaConf.to_container(cfg, resolve=True)))
            lg.log_metrics({k: v for k, v in metrics.items() if k.startswith("test/")})
            lg.save()
    record = {
        "task": cfg.task.name, "data_task": dm.task, "data_root": str(dm.root) if dm.root else "synthetic",
        "arm": dm.arm, "inputs": str(dm.inputs), "hz": dm.hz, "cv": cfg.cv.name,
        "fold": str(cfg.cv.fold) if cfg.cv.name in ("louo", "loso", "files", "group_kfold") else None,
        "split": dm.description, "pool": dm.pool_record, "ensemble": module.ensemble, "members": members,
        "seed": seed, "metrics": metrics,
        "windows": dm.sizes, "epochs": trainer.current_epoch, "global_step": trainer.global_step,
        "tested_checkpoint": "best" if use_best else "last", "wall_time_s": round(time.time() - t0, 2),
        **reuse_key(cfg, module.data_identity["fingerprint"]), "model": cfg.model.get("name", "transformer"),
        "regime": module.REGIME, "n_params": sum(p.numel() for p in module.parameters()),
        "headline": module.headline(), "direction": cfg.task.direction,
        "monitor": cfg.task.monitor, "validation": val, "data_issues": data_issues,
        "calibration": calibration, "rivals": {k: list(v) for k, v in module.RIVALS.items()},
        "gesture_names": module.class_names,  # class k's name as the dataset writes it (reports' labels)
    }
    if not dm.has_test:
        record.update(final=True, headline=[k for k in metrics if k != "val/loss"][:6],
                      note="trained on every labelled trial (every user): a model for use, not a LOUO figure; "
                           "metrics are the validation trials'")
    bad = sorted(k for k, v in metrics.items() if isinstance(v, float) and not math.isfinite(v)
                 and k.startswith("test/") and k in record["headline"])
    if bad:
        raise FloatingPointError(f"test metrics {bad} are not finite: the model's outputs are NaN/inf")
    atomic_write_text(out / "metrics.json", json.dumps(record, indent=2))
    log.debug("test metrics: %s", json.dumps({k: round(v, 4) for k, v in metrics.items()
                                              if "by_gesture" not in k}))
    if console:
        print(summary(record, out))  # the console's last lines
    return metrics.get(metric_name, math.nan)


def score_members(module, test) -> list[dict] | None:
    """An ensemble's members, each scored alone on the same weights by test() (one run of the module's test loop,
    returning its metrics); None for one model. The ensemble's own outputs and metrics are kept for the analysis
    that follows."""
    if not isinstance(module.net, Ensemble):
        return None
    kept, final = module.outputs, module.final_test_metrics
    members = []
    for i in range(len(module.net)):
        with module.net.member(i):
            members.append(test())
    module.outputs, module.final_test_metrics = kept, final
    return members


def tested(trainer, module, dm) -> dict:
    """The module's test loop on dm's test split with this trainer: its metrics."""
    trainer.test(module, datamodule=dm, verbose=False)
    return module.final_test_metrics


def analyse(module, dm, out: Path) -> tuple[dict, dict]:
    """The task's test analysis; its figures are written as PNG files into out/plots and returned as images
    [H, W, RGBA] (each drawn once, for the file and TensorBoard alike)."""
    import matplotlib.pyplot as plt
    from PIL import Image

    folder = out / "plots"
    folder.mkdir(parents=True, exist_ok=True)
    metrics, figures = module.analyse(dm, out)
    images = {}
    for tag, fig in figures.items():
        fig.set_dpi(100)
        fig.canvas.draw()
        images[tag] = np.asarray(fig.canvas.buffer_rgba()).copy()
        Image.fromarray(images[tag]).save(folder / f"{tag.removeprefix('test/')}.png")
    plt.close("all")
    return metrics, images


def summary(record: dict, out: Path) -> str:
    """The end of a run on the console: headline test metrics beside the trivial baselines, and where it is."""
    m = record["metrics"]
    rows = [(k, m[k]) for k in record["headline"] if k in m]
    width = max(len(k) for k, _ in rows) if rows else 0
    data = "synthetic " + record["data_task"] if record["data_root"] == "synthetic" else record["data_task"]
    lines = [f"surgformer: {record['task']} on {data} ({record.get('inputs', record['arm'])}, {record['hz']} Hz), "
             f"{record['split']}"]
    lines += [f"  {k:<{width}}  {v:.4f}" for k, v in rows]
    lines.append(f"  run folder: {out}")
    return "\n".join(lines)


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        else:
            out[key] = v if isinstance(v, (int, float, str, bool)) else str(v)
    return out


__all__ = ["EXIT_INTERRUPTED", "FolderInUse", "Interrupted", "build", "is_rank_zero", "train"]
