"""Sweep bookkeeping around `surgformer.run.train`: the Hydra entry (`run_job`), re-run sweeps that train each
job once, failed and skipped jobs recorded instead of ending the sweep, and DDP ranks inside a multirun.

Exit codes of `python train.py`: 0 done; 1 a run failed (or, in a multirun, a job failed: the report is written
first); 2 a configuration or data error (one line names the key or file); 143 stopped by SIGTERM."""

from __future__ import annotations

import errno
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

from surgformer.config import reuse_key, user_error
from surgformer.errors import ConfigError
from surgformer.files import atomic_write_text
from surgformer.folders import FolderInUse, accept_hydra, discard_hydra
from surgformer.report.collect import wanted_jobs
from surgformer.run import Interrupted, train

log = logging.getLogger("surgformer")
EXIT_USAGE = 2
started = False  # set once Hydra has composed a config and handed it over: an exit 1 before is Hydra's config error


def run_job(cfg: DictConfig) -> float:
    """The Hydra entry. A plain run raises as usual (a configuration or data error: one line, exit 2). In a
    multirun a job whose resolved config already has a result under the multirun root is not trained again, an
    invalid configuration is skipped and a crash is recorded (skipped.json / failed.json in the job folder), so
    the other jobs go on and the sweep report lists them; a SIGTERM ends the whole sweep (exit 143)."""
    global started
    started = True
    hc = HydraConfig.get()
    out = Path(cfg.paths.output_dir)
    if hc.mode != RunMode.MULTIRUN:
        try:
            return _plain_run(cfg)
        finally:
            discard_hydra(out)  # left only by a refused run (an accepted one renamed it .hydra)
    _ddp_ranks_run_this_job()
    out.mkdir(parents=True, exist_ok=True)
    label = _name_lines(out.parent, hc)
    try:
        return _run_sweep_job(cfg, out)
    finally:
        discard_hydra(out)
        _progress(out.parent, label, hc)


def _plain_run(cfg: DictConfig) -> float:
    """A run outside a multirun: a configuration or data error is one line and exit 2, a full disk one line and
    exit 1 (what is kept said), SIGTERM exit 143."""
    try:
        return train(cfg)
    except Interrupted as e:
        print(f"surgformer: {e}", file=sys.stderr)
        raise
    except OSError as e:
        if e.errno != errno.ENOSPC:
            raise
        print(f"error: no space left on device ({e.filename or 'a checkpoint or record'}): the last complete "
              f"checkpoint is kept in {Path(cfg.paths.output_dir) / 'checkpoints'}; free space, then resume with "
              f"the same overrides plus hydra.run.dir={cfg.paths.output_dir} ckpt_path=last", file=sys.stderr)
        raise SystemExit(1) from None
    except Exception as e:
        if (err := user_error(e)) is None:
            raise
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE) from None


def _run_sweep_job(cfg: DictConfig, out: Path) -> float:
    key = reuse_key(cfg) if cfg.get("reuse", True) else None  # hashes every byte of the data: once, handed on
    done = find_done(out.parent.parent, key) if key else None  # <root>/<sweep>/<job>
    if done is not None:
        record = json.loads(done.read_text())
        if done.parent.resolve() != out.resolve():  # never overwrite the record that is reused
            atomic_write_text(out / "metrics.json", json.dumps({**record, "reused_from": str(done.parent)}, indent=2))
        log.info("already done in %s: not trained again", done.parent)
        accept_hydra(out)
        return record["metrics"][cfg.optimized_metric]
    env = dict(os.environ)
    try:
        return train(cfg, console=False, fingerprint=key and key["data_fingerprint"])
    except FolderInUse as e:  # another sweep's job: its folder and verdicts are its own
        log.error("not run: %s", e)
        return float("nan")
    except Interrupted as e:
        accept_hydra(out)
        (out / "failed.json").write_text(json.dumps({"error": str(e), "interrupted": True}, indent=2))
        print(f"surgformer: {e}", file=sys.stderr)
        raise
    except Exception as e:  # noqa: BLE001 - one job's crash must not end the sweep
        if isinstance(err := user_error(e), ConfigError):  # e.g. a grid point whose head count does not divide
            # its width; a data error stays a failure (the data, not the grid point, needs fixing)
            accept_hydra(out)  # the report labels the skipped job by its overrides
            (out / "failed.json").unlink(missing_ok=True)  # this attempt's verdict replaces an earlier one's
            (out / "skipped.json").write_text(json.dumps({"reason": f"invalid configuration: {err}"}, indent=2))
            log.error("skipped, invalid configuration: %s", err)
            return float("nan")
        accept_hydra(out)
        (out / "skipped.json").unlink(missing_ok=True)
        (out / "failed.json").write_text(json.dumps({"error": f"{type(e).__name__}: {e}",
                                                     "traceback": traceback.format_exc()}, indent=2))
        log.exception("job failed")
    finally:  # a DDP job leaves its process group and rank variables behind: the next job starts clean
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
        os.environ.clear()
        os.environ.update(env)
    return float("nan")


class _JobName(logging.Filter):
    """Prefix every line this job logs with its name (the overrides that tell it from the sweep's other jobs), so
    two jobs' lines interleaved on one console can be told apart."""

    def __init__(self, label: str):
        super().__init__()
        self.label = label

    def filter(self, record):
        if not getattr(record, "_named", False):
            record.msg, record._named = f"[{self.label}] {record.msg}", True
        return True


def _varying(sweep_dir: Path) -> list[str]:
    try:
        jobs = wanted_jobs(sweep_dir)
    except ValueError:
        return []
    keys = sorted({k for j in jobs for k in j})
    return [k for k in keys if len({j.get(k) for j in jobs}) > 1]


def _name_lines(sweep_dir: Path, hc) -> str:
    over = dict(o.split("=", 1) for o in hc.overrides.task if "=" in o)
    keys = _varying(sweep_dir) or sorted(over)
    label = ",".join(f"{k.removeprefix('cv.')}={over[k]}" for k in keys if k in over) or f"job {hc.job.num}"
    for name in ("surgformer", "lightning.pytorch.utilities.rank_zero"):
        lg = logging.getLogger(name)
        lg.filters = [f for f in lg.filters if not isinstance(f, _JobName)] + [_JobName(label)]
    return label


def _progress(sweep_dir: Path, label: str, hc) -> None:
    """One line per finished job: its headline metrics, how many of the sweep's jobs are done and about how long
    the rest will take (the mean time of the jobs trained so far, over the launcher's parallel jobs)."""
    try:
        n = len(wanted_jobs(sweep_dir))
    except ValueError:
        return
    if not n:
        return
    done, times, record = 0, [], None
    for job in sweep_dir.iterdir():
        if not job.is_dir():
            continue
        finished = [f for f in ("metrics.json", "failed.json", "skipped.json") if (job / f).is_file()]
        done += bool(finished)
        if "metrics.json" in finished:
            try:
                rec = json.loads((job / "metrics.json").read_text())
            except (OSError, ValueError):
                continue
            if "reused_from" not in rec and rec.get("wall_time_s"):
                times.append(rec["wall_time_s"])
            if job.name == Path(hc.runtime.output_dir).name:
                record = rec
    parallel = max(1, int(OmegaConf.select(hc, "launcher.n_jobs", default=1) or 1))
    left = (n - done) * (sum(times) / len(times)) / parallel / 60 if times else float("nan")
    shown = ", ".join(f"{k.split('/', 1)[1]} {record['metrics'][k]:.4f}" for k in record.get("headline", [])[:3]
                      if k in record.get("metrics", {})) if record else "no result"
    eta = f", about {left:.0f} min left" if done < n and left == left else ""
    log.info("finished (%s); %d of %d done%s", shown, min(done, n), n, eta)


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


def find_done(root: Path, key: dict[str, str]) -> Path | None:
    """The metrics.json of an original (trained, not reused) run of this config, on the same data with the same
    code (`reuse_key`), under the multirun root."""
    for path in sorted(root.glob("*/*/metrics.json")):
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(record, dict) and all(record.get(k) == v for k, v in key.items()) and "reused_from" not in record:
            return path
    return None


__all__ = ["find_done", "run_job"]
