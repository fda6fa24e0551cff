"""Sweep bookkeeping around `surgformer.run.train`: the Hydra entry (`run_job`), re-run sweeps that train each
job once, failed and skipped jobs recorded instead of ending the sweep, DDP ranks inside a multirun, and the
config resolvers (registered by `register_resolvers()`, which the entry point calls).

Exit codes of `python train.py`: 0 done; 1 a run failed (or, in a multirun, a job failed: the report is written
first); 2 a configuration or data error (one line names the key or file); 143 stopped by SIGTERM."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import sys
import traceback
from pathlib import Path

import torch
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from surgformer.data.jigsaws import DataError
from surgformer.models import ConfigError
from surgformer.run import Interrupted, train

log = logging.getLogger("surgformer")
EXIT_USAGE = 2


def config_hash(cfg: DictConfig) -> str:
    """Identity of a job's resolved config, less where it writes (so a re-run sweep can find it again)."""
    cfg = cfg.copy()
    OmegaConf.set_struct(cfg, False)
    cfg.paths = {"output_dir": "<job folder>"}  # what callbacks and loggers derive from it resolves the same
    c = OmegaConf.to_container(cfg, resolve=True)
    c.pop("paths", None)
    c.pop("ckpt_path", None)
    return hashlib.sha1(json.dumps(c, sort_keys=True, default=str).encode()).hexdigest()


def run_job(cfg: DictConfig) -> float:
    """The Hydra entry. A plain run raises as usual (a configuration or data error: one line, exit 2). In a
    multirun a job whose resolved config already has a result under the multirun root is not trained again, an
    invalid configuration is skipped and a crash is recorded (skipped.json / failed.json in the job folder), so
    the other jobs go on and the sweep report lists them; a SIGTERM ends the whole sweep (exit 143)."""
    hc = HydraConfig.get()
    if hc.mode != RunMode.MULTIRUN:
        try:
            return train(cfg)
        except (ConfigError, DataError) as e:
            print(f"error: {e}", file=sys.stderr)
            raise SystemExit(EXIT_USAGE) from None
        except Interrupted as e:
            print(f"surgformer: {e}", file=sys.stderr)
            raise
    _ddp_ranks_run_this_job()
    out = Path(cfg.paths.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    done = find_done(out.parent.parent, config_hash(cfg))  # <multirun root>/<sweep>/<job>
    if done is not None:
        record = json.loads(done.read_text())
        if done.parent.resolve() != out.resolve():  # never overwrite the record that is reused
            (out / "metrics.json").write_text(json.dumps({**record, "reused_from": str(done.parent)}, indent=2))
        log.info("already done in %s: not trained again", done.parent)
        return record["metrics"][cfg.optimized_metric]
    for stale in ("failed.json", "skipped.json"):  # this attempt replaces an earlier one's verdict
        (out / stale).unlink(missing_ok=True)
    env = dict(os.environ)
    try:
        return train(cfg)
    except Interrupted as e:
        (out / "failed.json").write_text(json.dumps({"error": str(e), "interrupted": True}, indent=2))
        print(f"surgformer: {e}", file=sys.stderr)
        raise
    except ConfigError as e:  # e.g. a grid point whose head count does not divide its width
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


def find_done(root: Path, key: str) -> Path | None:
    """The metrics.json of an original (trained, not reused) run of this config under the multirun root."""
    for path in sorted(root.glob("*/*/metrics.json")):
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(record, dict) and record.get("config_hash") == key and "reused_from" not in record:
            return path
    return None


# ---------------------------------------------------------------- resolvers

def _configured_data(data: DictConfig):
    from surgformer.data.datamodule import load_data

    d = OmegaConf.to_container(data, resolve=True)
    if d.get("source") == "jigsaws" and not d.get("root"):
        raise ConfigError("data=jigsaws needs data.root=/path/to/JIGSAWS")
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


def feature_width(arm: str, features: str) -> int:
    """Resolver: how many kinematics columns a feature set reads (38 for one arm group)."""
    from surgformer.data.jigsaws import feature_columns

    return len(feature_columns(arm, features))


RESOLVERS = {"louo_users": louo_users, "loso_trials": loso_trials, "unique_dir": unique_dir, "divisors": divisors,
             "job_dir": job_dir, "feature_width": feature_width, "sum": lambda *xs: sum(int(x) for x in xs)}


def register_resolvers() -> None:
    """The resolvers conf/ uses; called by the entry point (and by anything composing configs itself)."""
    for name, fn in RESOLVERS.items():
        if not OmegaConf.has_resolver(name):
            OmegaConf.register_new_resolver(name, fn, use_cache=True)


__all__ = ["config_hash", "find_done", "register_resolvers", "run_job"]
