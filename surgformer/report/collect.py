"""Finding the jobs of a sweep folder: done (metrics.json), failed, skipped, or missing (asked for, no result)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from surgformer.files import atomic_write_text

STATUS_FILES = {"metrics.json": "done", "failed.json": "failed", "skipped.json": "skipped"}


class NoSweep(ValueError):
    """A folder that holds no sweep (no job folder with a result or a Hydra record)."""


@dataclass
class Job:
    name: str
    status: str  # done | failed | skipped | missing
    overrides: dict[str, str] = field(default_factory=dict)
    record: dict = field(default_factory=dict)

    @property
    def config(self) -> str:
        """The configuration a fold belongs to: every override but the fold, the seed (seeds of a configuration
        are repeats of it, averaged per fold) and Hydra's own."""
        keep = [f"{k}={v}" for k, v in sorted(self.overrides.items()) if k not in ("cv.fold", "seed")
                and not k.startswith("hydra")]
        return ",".join(keep) or "(defaults)"


def overrides(job_dir: Path) -> dict[str, str]:
    """A job's command-line overrides (Hydra's .hydra/overrides.yaml; none where the job has no record). A damaged
    file is a ValueError naming it: read as "no overrides" it would label the fold with the default configuration."""
    path = job_dir / ".hydra" / "overrides.yaml"
    if not path.is_file():
        return {}
    try:
        items = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise ValueError(f"{path}: damaged ({type(e).__name__}): restore it, or remove the job folder to run the job "
                         "again") from None
    if items is None:
        return {}
    if not isinstance(items, list) or not all(isinstance(i, str) and "=" in i for i in items):
        raise ValueError(f"{path}: damaged (expected a list of key=value overrides, as Hydra writes): restore it, or "
                         "remove the job folder to run the job again")
    return dict(item.lstrip("+~").split("=", 1) for item in items)


def expected_jobs(config) -> list[dict[str, str]]:
    """The jobs a multirun asks for (its command-line sweeps times hydra.sweeper.params), as override dicts."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from omegaconf import OmegaConf

    args = list(config.hydra.overrides.task)
    params = config.hydra.sweeper.get("params")
    params = OmegaConf.to_container(params, resolve=True) if params is not None else {}
    given = {a.split("=", 1)[0].lstrip("+~") for a in args}
    args += [f"{k}={v}" for k, v in params.items() if k not in given]
    parsed = OverridesParser.create().parse_overrides(args)
    jobs = []
    for batch in BasicSweeper.split_arguments(parsed, None):
        jobs += [dict(o.lstrip("+~").split("=", 1) for o in job) for job in batch]
    return jobs


def wanted_jobs(sweep_dir: Path) -> list[dict[str, str]]:
    """The jobs the sweep asked for (expected_jobs.json, written when it started; [] for a folder without one).
    A damaged file is rebuilt from the sweep's multirun.yaml, else a ValueError names it: a damaged expectation
    must never read as "no job is missing"."""
    path = sweep_dir / "expected_jobs.json"
    if not path.exists():
        return []
    try:
        jobs = json.loads(path.read_text())
        if isinstance(jobs, list) and all(isinstance(j, dict) and all(isinstance(k, str) and isinstance(v, str)
                                                                      for k, v in j.items()) for j in jobs):
            return jobs
        problem = "not a list of jobs' overrides"
    except (OSError, ValueError) as e:
        problem = f"unreadable: {e}"
    try:
        from omegaconf import OmegaConf

        from surgformer.config import register_resolvers

        register_resolvers()
        jobs = expected_jobs(OmegaConf.load(sweep_dir / "multirun.yaml"))
    except Exception as e:  # noqa: BLE001 - Hydra's and OmegaConf's own error kinds: the message says what failed
        raise ValueError(f"{path} is damaged ({problem}) and {sweep_dir / 'multirun.yaml'} cannot rebuild it "
                         f"({type(e).__name__}: {str(e).splitlines()[0][:100]}): which jobs the sweep asked for is "
                         "unknown; delete the file to report only the jobs present") from None
    atomic_write_text(path, json.dumps(jobs, indent=1))
    print(f"surgformer: {path} was damaged ({problem}): rebuilt from multirun.yaml ({len(jobs)} jobs)")
    return jobs


def _read(path: Path, status: str) -> tuple[str, dict]:
    """A status file's record; an unreadable one makes the job failed, naming the file."""
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        return "failed", {"error": f"unreadable {path}: {type(e).__name__}: {e}"}
    if not isinstance(record, dict) or (status == "done" and not isinstance(record.get("metrics"), dict)):
        return "failed", {"error": f"{path} holds no 'metrics' record (damaged or not a surgformer result)"}
    return status, record


def collect(sweep_dir: str | Path) -> list[Job]:
    """Every job of a sweep folder. Raises NoSweep for a missing folder or one that holds no sweep."""
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        raise NoSweep(f"{sweep_dir}: no such folder")
    jobs = []
    for d in sorted(p for p in sweep_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
        status = next((s for f, s in STATUS_FILES.items() if (d / f).is_file()), None)
        if status is None and not (d / ".hydra").is_dir():
            continue
        record = {}
        if status:
            status, record = _read(d / next(f for f, s in STATUS_FILES.items() if s == status), status)
        jobs.append(Job(d.name, status or "missing", overrides(d), record))
    present = [j.overrides for j in jobs]
    for exp in wanted_jobs(sweep_dir):
        if not any(all(o.get(k) == v for k, v in exp.items()) for o in present):
            jobs.append(Job(",".join(f"{k}={v}" for k, v in sorted(exp.items())), "missing", exp))
    if not jobs:
        raise NoSweep(f"{sweep_dir} holds no sweep: no job folder with metrics.json, failed.json, skipped.json "
                      "or .hydra/ (point the report at a multirun folder)")
    return jobs
