"""`train(cfg)`: one run from a composed Hydra config; returns the metric that sweeps optimise."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import random
import sys
import time
import traceback
from pathlib import Path

import lightning as L
import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from hydra.utils import instantiate
from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint
from lightning.pytorch.loggers import TensorBoardLogger
from omegaconf import DictConfig, OmegaConf

from surgformer import plots, segmental
from surgformer.baselines import baselines
from surgformer.data.datamodule import WindowDataModule, load_data
from surgformer.models.transformer import ConfigError
from surgformer.tasks import TASKS, TrajectoryPrediction

log = logging.getLogger("surgformer")


def build(cfg: DictConfig, seed: int):
    """The task's LightningModule (checked first: a bad head count fails before any data is read) and its
    data module, set up and with the training normalisation copied into the module."""
    if cfg.task.name not in TASKS:
        raise ConfigError(f"task.name must be one of {sorted(TASKS)}, got {cfg.task.name!r}")
    data = OmegaConf.to_container(cfg.data, resolve=True)
    module = TASKS[cfg.task.name](model=OmegaConf.to_container(cfg.model, resolve=True),
                                  optim=OmegaConf.to_container(cfg.optim, resolve=True), hz=data["hz"],
                                  t_obs=data["t_obs"], t_pred=data["t_pred"], seed=seed, arm=data["arm"],
                                  **OmegaConf.to_container(cfg.task.options, resolve=True))
    widths = module.dims()[:2]
    if widths != (cfg.task.d_enc, cfg.task.d_dec):
        raise ConfigError(f"task.d_enc/d_dec = {cfg.task.d_enc}/{cfg.task.d_dec} but {cfg.task.name} builds {widths}")
    dm = WindowDataModule(module.spec, cv=OmegaConf.to_container(cfg.cv, resolve=True), seed=seed, **data)
    dm.setup()
    module.set_normalization(dm.feat_norm, dm.pos_norm)
    return module, dm


def _resume_path(ckpt_path: str | None, ckpt_dir: Path) -> str | None:
    if ckpt_path is None:
        return None
    path = ckpt_dir / "last.ckpt" if ckpt_path == "last" else Path(ckpt_path)
    if not path.is_file():
        raise FileNotFoundError(f"ckpt_path={ckpt_path}: no checkpoint at {path} (to resume a run, pass its "
                                "folder as hydra.run.dir=<run dir> together with ckpt_path=last)")
    return str(path)


def train(cfg: DictConfig) -> float:
    t0 = time.time()
    metric_name = cfg.get("optimized_metric")
    if not metric_name:
        raise ConfigError("optimized_metric is not set: name the test metric that train() returns")
    out = Path(cfg.paths.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    seed = cfg.seed if cfg.seed is not None else random.randrange(2**31)  # None = random, 0 is a seed
    L.seed_everything(seed, workers=True)
    rank_zero = os.environ.get("LOCAL_RANK", "0") == "0" and os.environ.get("NODE_RANK", "0") == "0"
    if rank_zero:  # DDP ranks share the job folder: one writer
        OmegaConf.save(cfg, out / "config.yaml", resolve=True)

    module, dm = build(cfg, seed)
    log.info("%s on %s/%s (%s, %d Hz): %s; windows %s", cfg.task.name, dm.root or "synthetic", dm.task,
             dm.arm, dm.hz, dm.description, dm.sizes)
    ckpt_dir = out / "checkpoints"
    has_val = dm.sizes["val"] > 0
    checkpoint = ModelCheckpoint(dirpath=ckpt_dir, filename="best", save_last=True,
                                 monitor=cfg.task.monitor if has_val else None, mode=cfg.task.monitor_mode)
    logger = TensorBoardLogger(str(out), name="tb", version="", default_hp_metric=False)
    trainer = instantiate(cfg.trainer, logger=logger, callbacks=[checkpoint, LearningRateMonitor("step")],
                          default_root_dir=str(out))
    trainer.fit(module, datamodule=dm, ckpt_path=_resume_path(cfg.get("ckpt_path"), ckpt_dir))
    use_best = cfg.test_ckpt == "best" and has_val and checkpoint.best_model_path
    trainer.test(module, datamodule=dm, ckpt_path="best" if use_best else None, verbose=False)

    metrics = {**module.final_test_metrics, **baselines(dm, cfg.task.name)}
    if metric_name not in metrics:
        raise ConfigError(f"optimized_metric={metric_name!r} is not a test metric of {cfg.task.name}; "
                          f"available: {sorted(k for k in metrics if k.startswith('test/'))}")
    if not trainer.is_global_zero:
        return metrics[metric_name]
    extra, figures = _trial_outputs(module, dm, cfg.task.name, out)
    metrics.update(extra)
    for tag, fig in figures.items():
        logger.experiment.add_figure(tag, fig)
    logger.log_hyperparams(_flat(OmegaConf.to_container(cfg, resolve=True)),
                           {k: v for k, v in metrics.items() if k.startswith("test/")})
    logger.experiment.flush()  # on disk when train() returns, not when the writer's thread gets to it
    record = {
        "task": cfg.task.name, "data_task": dm.task, "data_root": str(dm.root) if dm.root else "synthetic",
        "arm": dm.arm, "hz": dm.hz, "cv": cfg.cv.name,
        "fold": str(cfg.cv.fold) if cfg.cv.name in ("louo", "loso") else None,
        "split": dm.description, "seed": seed, "metrics": metrics,
        "windows": dm.sizes, "epochs": trainer.current_epoch, "global_step": trainer.global_step,
        "tested_checkpoint": "best" if use_best else "last", "wall_time_s": round(time.time() - t0, 2),
        "config_hash": config_hash(cfg),
    }
    (out / "metrics.json").write_text(json.dumps(record, indent=2))
    log.info("test metrics: %s", json.dumps({k: round(v, 4) for k, v in metrics.items()}))
    return metrics[metric_name]


def config_hash(cfg: DictConfig) -> str:
    """Identity of a job's resolved config, less where it writes (so a re-run sweep can find it again)."""
    c = OmegaConf.to_container(cfg, resolve=True)
    c.pop("paths", None)
    c.pop("ckpt_path", None)
    return hashlib.sha1(json.dumps(c, sort_keys=True, default=str).encode()).hexdigest()


def run_job(cfg: DictConfig) -> float:
    """The Hydra entry: a plain run raises as usual. In a multirun a job whose resolved config already has a
    metrics.json under the multirun root is not trained again, an invalid configuration is skipped and a
    crash is recorded (skipped.json / failed.json in the job folder) so the other jobs go on and the sweep
    report lists them."""
    hc = HydraConfig.get()
    if hc.mode != RunMode.MULTIRUN:
        return train(cfg)
    _ddp_ranks_run_this_job()
    out = Path(cfg.paths.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    done = _find_done(out.parent.parent, config_hash(cfg))  # <multirun root>/<sweep>/<job>
    if done is not None:
        record = json.loads(done.read_text())
        record["reused_from"] = str(done.parent)
        (out / "metrics.json").write_text(json.dumps(record, indent=2))
        log.info("already done in %s: not trained again", done.parent)
        return record["metrics"][cfg.optimized_metric]
    env = dict(os.environ)
    try:
        return train(cfg)
    except ConfigError as e:
        (out / "skipped.json").write_text(json.dumps({"reason": f"invalid configuration: {e}"}, indent=2))
        log.error("skipped, invalid configuration: %s", e)
    except Exception as e:  # noqa: BLE001 - one job's crash must not end the sweep
        (out / "failed.json").write_text(json.dumps({"error": f"{type(e).__name__}: {e}",
                                                     "traceback": traceback.format_exc()}, indent=2))
        log.exception("job failed")
    finally:  # a DDP job leaves its process group and rank variables behind: the next job starts clean
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
        os.environ.clear()
        os.environ.update(env)
    return float("nan")


def _ddp_ranks_run_this_job() -> None:
    """Lightning starts DDP ranks 1.. by re-running the script with sys.argv, which inside a multirun is the whole
    sweep again. Start them with this job's own overrides, in its folder, as a single run instead."""
    from hydra.utils import get_original_cwd, to_absolute_path
    from lightning.fabric.strategies.launchers import subprocess_script as fabric_launcher
    from lightning.pytorch.strategies.launchers import subprocess_script as trainer_launcher

    def command(local_rank: int):
        hc = HydraConfig.get()
        cmd = [sys.executable, to_absolute_path(sys.argv[0]), *hc.overrides.task,
               f"hydra.run.dir='{hc.runtime.output_dir}'", "hydra.output_subdir=null", "hydra.mode=RUN",
               f"hydra.job.name=ddp_rank_{local_rank}"]
        return cmd, get_original_cwd()

    fabric_launcher._hydra_subprocess_cmd = trainer_launcher._hydra_subprocess_cmd = command


def _find_done(root: Path, key: str) -> Path | None:
    for path in sorted(root.glob("*/*/metrics.json")):
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if record.get("config_hash") == key and "reused_from" not in record:
            return path
    return None


def _configured_data(data: DictConfig):
    d = OmegaConf.to_container(data, resolve=True)
    return load_data(d["root"], d["task"], d.get("cache_dir"), d.get("use_cache", True), d.get("synthetic"),
                     d.get("max_bad_fraction", 0.05))


def louo_users(data: DictConfig) -> str:
    """Resolver for LOUO sweeps: the users present in the configured data, as a Hydra choice list."""
    return ",".join(_configured_data(data).users)


def loso_trials(data: DictConfig) -> str:
    """Resolver for LOSO sweeps: the trial numbers (JIGSAWS' super trials) present in the configured data."""
    return ",".join(str(n) for n in sorted({t.number for t in _configured_data(data).trials}))


def unique_dir(base: str) -> str:
    """Resolver: `base`, or `base-2`, `base-3`..., created atomically so two sweeps never share a folder."""
    for i in range(1, 10_000):
        path = Path(base if i == 1 else f"{base}-{i}")
        try:
            path.mkdir(parents=True, exist_ok=False)
            return str(path)
        except FileExistsError:
            continue
    raise RuntimeError(f"no free sweep folder next to {base}")


def job_dir(name: str) -> str:
    """Resolver for sweep job folders: the job's overrides (`task=..,model.N=..,cv.fold=..`), shortened with a
    hash where they would pass the file-name limit (the full list is in the job's .hydra/overrides.yaml).
    A path in an override (data.root=/a/b) keeps one folder level: its slashes become '_'."""
    name = name.replace("/", "_")
    if len(name) <= 200:
        return name or "defaults"
    return f"{name[:180]}..{hashlib.sha1(name.encode()).hexdigest()[:8]}"


def divisors(d: int) -> str:
    """Resolver for head-count grids: the head counts that divide a model width."""
    return ",".join(str(k) for k in range(1, int(d) + 1) if int(d) % k == 0)


for _name, _fn in (("louo_users", louo_users), ("loso_trials", loso_trials), ("unique_dir", unique_dir),
                   ("divisors", divisors), ("job_dir", job_dir)):
    if not OmegaConf.has_resolver(_name):
        OmegaConf.register_new_resolver(_name, _fn, use_cache=True)


def _trial_outputs(module, dm, task: str, out: Path) -> tuple[dict, dict]:
    """What the test windows say about whole trials: per-frame labels and segmental metrics (gesture tasks,
    trials.json and a timeline per trial) or errors per gesture being performed and tooltip paths
    (trajectory). Returns (metrics, figures)."""
    o = module.test_outputs()
    folder = out / "plots"
    folder.mkdir(parents=True, exist_ok=True)
    figures = {}
    if task == "traj_pred":
        metrics, fig = _per_gesture(o, dm)
        figures[f"test/{task}_errors_by_gesture"] = fig
        trial = int(o["trial"].min())
        sel = o["trial"] == trial
        name = dm.seqs.names[trial]
        figures[f"test/{task}_{name}"] = plots.trajectory_paths(
            o["t"][sel] + dm.spec.obs + dm.spec.pred - 1, o["pred"][sel], o["true"][sel], dm.hz,
            f"{name}: tooltip positions {dm.spec.pred / dm.hz:g} s ahead")
    else:
        first = 0 if task == "gesture_recog" else dm.spec.obs
        trials, metrics = segmental.whole_trials(o, dm.seqs, first)
        what = "recognition" if task == "gesture_recog" else f"prediction {dm.spec.pred / dm.hz:g} s ahead"
        for name, tr in trials.items():
            figures[f"test/{task}_{name}"] = plots.gesture_timeline(
                {"online": tr["online"], "offline": tr["offline"], "ground truth": tr["true"]}, dm.hz,
                f"{name}: {what}, online (window ending at each frame) and offline (windows averaged)")
        (out / "trials.json").write_text(json.dumps({n: tr["metrics"] for n, tr in trials.items()}, indent=2))
    for tag, fig in figures.items():
        fig.savefig(folder / f"{tag.removeprefix('test/')}.png", dpi=100)
    return metrics, figures


def _per_gesture(o: dict, dm) -> tuple[dict, object]:
    """Trajectory MAE/RMSE of d at the last predicted step, by the gesture performed then, beside constant
    position (the paper's planned ablation: which gestures are hard to forecast)."""
    held, true = torch.from_numpy(o["held"]).double(), torch.from_numpy(o["true"]).double()
    d = TrajectoryPrediction.with_distance
    err = {"model": (d(torch.from_numpy(o["pred"]).double()) - d(true))[:, [3, 7]],
           "constant_position": (d(held) - d(true))[:, [3, 7]]}
    metrics, rows = {}, []
    for g in np.unique(o["gesture"]):
        sel = torch.from_numpy(o["gesture"] == g)
        for name, e in err.items():
            prefix = f"test/by_gesture/G{g}/" if name == "model" else f"baseline/by_gesture/G{g}/{name}/"
            metrics[prefix + "mae_d"] = float(e[sel].abs().mean())
            metrics[prefix + "rmse_d"] = float(e[sel].pow(2).mean(0).sqrt().mean())
        metrics[f"test/by_gesture/G{g}/windows"] = int(sel.sum())
        rows.append((int(g), metrics[f"test/by_gesture/G{g}/mae_d"],
                     metrics[f"baseline/by_gesture/G{g}/constant_position/mae_d"], int(sel.sum())))
    g, model, base, n = zip(*rows)
    fig = plots.per_gesture_errors(list(g), list(model), list(base), list(n), "MAE d",
                                   "trajectory error at the last predicted step, by gesture performed")
    return metrics, fig


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        else:
            out[key] = v if isinstance(v, (int, float, str, bool)) else str(v)
    return out


__all__ = ["train", "build", "run_job"]
