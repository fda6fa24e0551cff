"""What a composed config must hold before anything runs: the checks that name a key, the identity of a job's
config (what a re-run sweep finds again), and the resolvers conf/ uses (`register_resolvers()`, called by the
entry point and by anything composing configs itself)."""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from surgformer.data.datamodule import load_data
from surgformer.data.jigsaws import feature_width
from surgformer.data.windows import rate_step, samples
from surgformer.errors import ConfigError


def check_root(data) -> None:
    if data.get("source") == "jigsaws" and not data.get("root"):
        raise ConfigError("data=jigsaws needs data.root=/path/to/JIGSAWS (the folder that holds <Task>/kinematics "
                          "and <Task>/transcriptions); without data=jigsaws the synthetic data is used")


def check_config(cfg: DictConfig) -> None:
    """Values that would otherwise fail deep inside torch after the data has loaded, each named by its key."""
    d, t = cfg.data, cfg.trainer

    def positive_int(key, value):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ConfigError(f"{key} must be a positive whole number, got {value!r}")

    positive_int("data.batch_size", d.batch_size)
    positive_int("trainer.max_epochs", t.max_epochs)  # a run that trains no step records no result
    if d.get("trials_per_batch") is not None:
        positive_int("data.trials_per_batch", d.trials_per_batch)
    for key in ("hz",):
        if isinstance(d[key], bool) or not isinstance(d[key], int):
            raise ConfigError(f"data.{key} must be a whole number of Hz dividing 30, got {d[key]!r}")
        rate_step(d[key])
    for key in ("t_obs", "t_pred"):
        value = d[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
            raise ConfigError(f"data.{key} must be a positive number of seconds, got {value!r}")
        samples(float(value), d.hz)
    if not 0 <= cfg.cv.get("val_frac", 0) < 1:
        raise ConfigError(f"cv.val_frac must be in [0, 1), got {cfg.cv.val_frac}")
    check_root(d)


def config_hash(cfg: DictConfig) -> str:
    """Identity of a job's resolved config, less where it writes (so a re-run sweep can find it again)."""
    cfg = cfg.copy()
    OmegaConf.set_struct(cfg, False)
    cfg.paths = {"output_dir": "<job folder>"}  # what callbacks and loggers derive from it resolves the same
    c = OmegaConf.to_container(cfg, resolve=True)
    c.pop("paths", None)
    c.pop("ckpt_path", None)
    return hashlib.sha1(json.dumps(c, sort_keys=True, default=str).encode()).hexdigest()


# ---------------------------------------------------------------- resolvers

def _configured_data(data: DictConfig):
    d = OmegaConf.to_container(data, resolve=True)
    check_root(d)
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


RESOLVERS = {"louo_users": louo_users, "loso_trials": loso_trials, "unique_dir": unique_dir, "divisors": divisors,
             "job_dir": job_dir, "feature_width": feature_width, "sum": lambda *xs: sum(int(x) for x in xs)}


def register_resolvers() -> None:
    """The resolvers conf/ uses; called by the entry point (and by anything composing configs itself)."""
    for name, fn in RESOLVERS.items():
        if not OmegaConf.has_resolver(name):
            OmegaConf.register_new_resolver(name, fn, use_cache=True)


__all__ = ["check_config", "check_root", "config_hash", "register_resolvers"]


def implied_model(args: list[str], conf: Path) -> list[str]:
    """The command line, plus `model=transformer` where it sets a key of the paper's Transformer (`model.N=1,2,4`)
    that the task's default model does not have and names no model (nor an experiment or sweep that picks
    one): `python train.py -m task=gesture_pred model.N=1,2,4` compares three Transformers, not three copies
    of the task's default MS-TCN."""
    from surgformer.models import MODELS, Transformer

    keys = [a.split("=", 1)[0].removeprefix("model.") for a in args if a.startswith("model.") and "=" in a]
    if not keys or any(a.startswith(("model=", "+experiment", "experiment=", "sweep=grid", "sweep=optuna"))
                       for a in args):
        return args
    task = next((a.split("=", 1)[1] for a in args if a.startswith("task=")), None)
    task = task or next(d["task"] for d in OmegaConf.load(conf / "train.yaml").defaults if isinstance(d, dict)
                        and "task" in d)
    path = conf / "task" / f"{task}.yaml"
    defaults = OmegaConf.load(path).get("defaults", []) if path.is_file() else []
    default = next((d["override /model"] for d in defaults if "override /model" in d), "transformer")
    own = MODELS.get(default, Transformer).KEYS
    if all(k in own for k in keys) or not all(k in Transformer.KEYS for k in keys):
        return args
    print(f"surgformer: model.{next(k for k in keys if k not in own)} is a key of the paper's Transformer, not of "
          f"{task}'s default model {default}: model=transformer", file=sys.stderr)
    at = next(i for i, a in enumerate(args) if a.startswith("model."))  # among the overrides: argparse keeps them
    return [*args[:at], "model=transformer", *args[at:]]
