"""What a composed config must hold before anything runs: the checks that name a key, the identity of a job's
config (what a re-run sweep finds again), and the resolvers conf/ uses (`register_resolvers()`, called by the
entry point and by anything composing configs itself)."""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import sys
from pathlib import Path

from omegaconf import DictConfig, ListConfig, OmegaConf

from surgformer.data import folds
from surgformer.data.cache import default_cache_dir
from surgformer.data.datamodule import input_width, load_data, pool_list
from surgformer.data.schema import DataError
from surgformer.data.synthetic import ensure_synthetic
from surgformer.data.windows import rate_step, samples
from surgformer.errors import ConfigError
from surgformer.files import CONF
from surgformer.tasks import TASKS


def user_error(e: BaseException) -> Exception | None:
    """The configuration or data error behind `e`, if any: OmegaConf wraps what a resolver raises (`data.arm=both`
    reaches the project's message as an InterpolationResolutionError)."""
    while e is not None:
        if isinstance(e, (ConfigError, DataError)):
            return e
        e = e.__cause__ or e.__context__
    return None


def run_cli(main, argv=None) -> int:
    """A command line's exit code: its own, or 2 with one line for a configuration, data, checkpoint or file
    error (no traceback): the same contract as train.py."""
    try:
        return main(argv) or 0
    except Exception as e:
        err = user_error(e) or (e if isinstance(e, OSError) else None)
        if err is None:
            raise
        print(f"error: {err}", file=sys.stderr)
        return 2


def check_root(data) -> None:
    if data.get("source") == "table" and not data.get("root"):
        raise ConfigError("data=table needs data.root=/path/to/recordings (a folder of CSV or Parquet files, "
                          "read through data.table's column map)")
    if data.get("source") == "jigsaws" and not data.get("root"):
        raise ConfigError("data=jigsaws needs data.root=/path/to/JIGSAWS (the folder that holds <Task>/kinematics "
                          "and <Task>/transcriptions); without data=jigsaws the synthetic data is used")


CHOICES = {"test_ckpt": ("last", "best"), "data.arm": ("mtm", "psm"),
           "data.source": ("synthetic", "jigsaws", "table"),
           "cv.name": ("louo", "loso", "files", "group_kfold", "holdout", "all"),
           "data.pool_mode": ("joint", "finetune")}
POSITIVE, COUNT, TINY = (1, None), (0, None), 1e-12  # a whole number >= 1; >= 0; the least positive real
# every numeric key of every config group: (lowest, highest or None) allowed; NaN and inf are refused for all, a
# list's elements are each in range (tests/test_reliability.py enumerates the composed configs against this)
RANGES = {"seed": (0, 2**32 - 1), "ensemble": POSITIVE, "task.d_enc": POSITIVE, "task.d_dec": POSITIVE,
          "data.max_bad_fraction": (0.0, 1.0), "data.finetune_frac": (0.0, 1.0), "data.t_obs": (TINY, None),
          "data.t_pred": (TINY, None), "data.hz": (1, 30), "data.batch_size": POSITIVE, "data.num_workers": COUNT,
          "data.trials_per_batch": POSITIVE, "data.crop_s": (TINY, None), "data.augment.rotate_deg": (0.0, 180.0),
          "data.augment.scale": (0.0, 0.999), "data.augment.time_warp": (0.0, 0.999),
          "data.synthetic.max_seconds": (TINY, None), "data.synthetic.seed": (0, 2**32 - 1),
          "data.synthetic.trials_per_user": POSITIVE, "data.table.max_gap_s": (TINY, None),
          "data.table.hz": (TINY, 1e5), "data.table.label_frames": (0, 1),
          "cv.train_frac": (1e-9, 0.999), "cv.val_frac": (0.0, 0.999), "cv.k": (2, 10_000),
          "optim.lr": (TINY, None), "optim.lr_factor": (TINY, None), "optim.weight_decay": (0.0, None),
          "optim.warmup": POSITIVE, "optim.eps": (1e-30, None), "optim.betas": (0.0, 0.999999),
          "trainer.max_epochs": POSITIVE, "trainer.log_every_n_steps": POSITIVE,
          "trainer.num_sanity_val_steps": (-1, None), "trainer.limit_train_batches": (0, None),
          "trainer.limit_val_batches": (0, None), "trainer.limit_test_batches": (0, None),
          **{f"model.{k}": POSITIVE for k in ("N", "channels", "d_ff", "d_model", "h_dec", "h_enc", "heads",
                                              "hidden", "kernel", "layers", "levels", "stages", "width")},
          "model.dropout": (0.0, 0.999), "model.lookahead_s": (0.0, None), "model.window_s": (TINY, None)}
LISTS = ("optim.betas",)  # the ranged keys that take a list of numbers (each element ranged)


# keys whose values are free-form or take more than one kind: a fold is a user letter or a trial number;
# Lightning takes (and checks) devices as 1, [0, 1] or "auto", precision as "32-true" or 16
OWNED = ("data", "data.synthetic", "data.augment", "data.table", "cv", "task", "optim")
FREE = ("task.options",  # the task's options dataclass checks them (task_options)
        "cv.fold", "trainer.devices", "trainer.precision", "trainer.accelerator", "trainer.strategy",
        "data.table.columns", "data.table.channels",  # the column map: checked by its reader (table_map.py)
        "data.features", "data.bodies", "data.track",  # what the model reads: checked by its input width (Inputs)
        "data.pool")  # a list of task names, checked by the data module


def _reference(cfg: DictConfig) -> dict:
    """The documented defaults of the configuration's chosen options, read from conf/: each key's type."""
    def load(*parts):
        path = CONF.joinpath(*parts)
        return OmegaConf.to_container(OmegaConf.load(path)) if path.is_file() else {}

    top = load("train.yaml")
    task = load("task", f"{cfg.task.get('name')}.yaml")
    if cfg.task.get("name") in TASKS:  # its options' defaults are their dataclass's
        task.setdefault("task", {})["options"] = TASKS[cfg.task.name].OPTIONS().as_dict()
    data = load("data", "synthetic.yaml") | load("data", f"{cfg.data.get('source')}.yaml")
    data.pop("defaults", None)
    return {**top, "data": data, "model": load("model", f"{cfg.model.get('name')}.yaml"),
            "cv": load("cv", f"{cfg.cv.get('name')}.yaml"), "trainer": load("trainer", "default.yaml"),
            "task": task.get("task", {})}


def documented_default(cfg: DictConfig, key: str):
    """`key`'s documented default (conf/) for the options `cfg` chose: what a run made before the key existed
    did (e.g. model.lookahead_s of an earlier online run: 0.0). Raises KeyError where conf has no such key."""
    node = _reference(cfg)
    for part in key.split("."):
        node = node[part]
    return node


def check_ranges(cfg: DictConfig) -> None:
    """Every ranged key (RANGES) a number in its range (each element of a list key), finite: else a ConfigError."""
    for key, (lo, hi) in RANGES.items():
        try:
            value = OmegaConf.select(cfg, key)
        except Exception as e:  # a resolver's error (task.d_enc reads data.table's map): the user's, by key
            if (err := user_error(e)) is None:
                raise
            raise ConfigError(str(err)) from None
        if isinstance(value, (list, ListConfig)) != (key in LISTS) and value is not None:
            raise ConfigError(f"{key} must be " + ("a list of numbers" if key in LISTS else "a number") +
                              f", got {value!r}")
        for v in value if key in LISTS else [value]:
            if v is None or (isinstance(v, str) and "${" in v):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(f"{key} must be a number, got {value!r}")
            if not math.isfinite(v) or v < lo or (hi is not None and v > hi):
                top = "inf" if hi is None else hi if isinstance(hi, int) else f"{hi:g}"
                raise ConfigError(f"{key} must be in [{lo:g}, {top}]" + (" (each)" if v is not value else "") +
                                  f", got {value!r}")


def check_types(cfg: DictConfig) -> None:
    """Every value a user sets has its documented default's type (a boolean is true or false, a number is a
    number), every enumerated key one of its values, every bounded number in range: else a ConfigError naming
    the key, before anything is built or read. `model.causal=no` is an error, not a true string."""

    def walk(ref, val, key):
        if key in FREE:
            return
        if isinstance(ref, dict) and isinstance(val, dict):
            extra = sorted(set(val) - set(ref) - {"defaults", "_target_"})
            if extra and ref and key in OWNED:  # a key no part of the project reads: a misspelt one
                raise ConfigError(f"{key}.{extra[0]} is not a key of {key} (its keys: {', '.join(ref)})")
            for k, r in ref.items():
                if k in val and k not in ("defaults", "_target_"):
                    walk(r, val[k], f"{key}.{k}" if key else k)
            return
        if ref is None or val is None or key in FREE or (isinstance(ref, str) and "${" in ref):
            return
        if isinstance(ref, list):
            if not isinstance(val, list) or len(val) != len(ref) or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) for v in val):
                raise ConfigError(f"{key} must be a list of {len(ref)} numbers (like {ref}), got {val!r}")
        elif isinstance(ref, bool):
            if not isinstance(val, bool):
                raise ConfigError(f"{key} must be true or false, got {val!r}")
        elif isinstance(ref, (int, float)):
            if isinstance(val, bool) or not isinstance(val, (int, float)) or (isinstance(ref, int) and
                                                                                isinstance(val, float)):
                raise ConfigError(f"{key} must be a{' whole' if isinstance(ref, int) else ''} number, got {val!r}")
            if not math.isfinite(val):  # NaN passes every comparison: a range check alone would let it through
                raise ConfigError(f"{key} must be a finite number, got {val!r}")
        elif isinstance(ref, str) and not isinstance(val, str):
            raise ConfigError(f"{key} must be a string (like {ref!r}), got {val!r}")

    for key, choices in CHOICES.items():
        value = OmegaConf.select(cfg, key)
        if value is not None and value not in choices:
            raise ConfigError(f"{key} must be one of {', '.join(choices)}, got {value!r}")
    check_ranges(cfg)

    ref = _reference(cfg)
    try:
        given = {k: OmegaConf.to_container(cfg[k], resolve=True) if OmegaConf.is_config(cfg[k]) else cfg[k]
                 for k in ref if k in cfg and k not in ("paths", "hydra", "callbacks", "logger", "defaults")}
    except Exception as e:  # a resolver's own error (an unknown arm) arrives wrapped by OmegaConf
        if (err := user_error(e)) is None:
            raise
        raise err from None
    walk(ref, given, "")
    task_options(cfg)


def task_options(cfg: DictConfig):
    """The configured task's options object (surgformer/tasks/options.py), checked: a ConfigError names the key."""
    name = cfg.task.get("name")
    if name not in TASKS:
        raise ConfigError(f"task.name must be one of {sorted(TASKS)}, got {name!r}")
    try:
        values = OmegaConf.to_container(cfg.task.get("options") or {}, resolve=True)
    except Exception as e:
        if (err := user_error(e)) is None:
            raise
        raise err from None
    return TASKS[name].OPTIONS.parse(values)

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
    if isinstance(d.hz, bool) or not isinstance(d.hz, int):
        raise ConfigError(f"data.hz must be a whole number of Hz dividing 30, got {d.hz!r}")
    rate_step(d.hz)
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
    for key in ("paths", "ckpt_path", "reuse"):
        c.pop(key, None)
    return hashlib.sha1(json.dumps(c, sort_keys=True, default=str).encode()).hexdigest()


def data_fingerprint(data: DictConfig | dict) -> str:
    """What the data is: the path and the content hash of every file the reader can read in the configured task
    folder and each pooled task's (the synthetic data's generated folders included), folder links followed as the
    reader follows them. Removing a user's trials, or editing a byte of a file, changes it."""
    d = OmegaConf.to_container(data, resolve=True) if isinstance(data, DictConfig) else dict(data)
    check_root(d)
    pool = pool_list(d.get("pool"))
    if d.get("root"):
        root = Path(d["root"]).expanduser()
        folders = [root] if d.get("source") == "table" else [root / t for t in [d["task"], *pool]]
    else:  # synthetic: each task (the pooled ones too) is a generated folder of its own
        folders = [ensure_synthetic(d.get("cache_dir") or default_cache_dir(), task=t, **(d.get("synthetic") or {}))
                   / t for t in [d["task"], *pool]]
    h = hashlib.sha1()
    for folder in folders:
        for f in _files(folder):
            try:
                digest = hashlib.sha1(f.read_bytes()).hexdigest()
            except OSError:  # a dangling link or an unreadable file: the reader reports it, the fingerprint names it
                digest = "unreadable"
            h.update(f"{f.relative_to(folder)}:{digest}\n".encode())
    return h.hexdigest()


def _files(folder: Path) -> list[Path]:
    """Every file under `folder`, sorted, through folder links too (a link back into the tree is walked once)."""
    out, seen = [], set()
    for top, dirs, files in os.walk(folder, followlinks=True):
        real = os.path.realpath(top)
        if real in seen:
            dirs[:] = []
            continue
        seen.add(real)
        out += [Path(top) / f for f in files]
    return sorted(out)


@functools.cache  # the source does not change while a process runs: hash it once, not per job
def code_version() -> str:
    """The package version and a hash of the source that trains and scores (surgformer/, less report/)."""
    from surgformer import __version__

    h = hashlib.sha1(__version__.encode())
    pkg = Path(__file__).resolve().parent
    for f in sorted(pkg.rglob("*.py")):
        if "report" not in f.relative_to(pkg).parts:
            h.update(f.read_bytes())
    return f"{__version__}+{h.hexdigest()[:12]}"


def reuse_key(cfg: DictConfig, fingerprint: str | None = None) -> dict[str, str]:
    """What a re-run sweep compares before reusing an earlier job's result: the resolved config, the data it
    reads and the code that trains it (all three in metrics.json); `fingerprint`: the data's, where the caller
    has hashed it already (it reads every byte of the data)."""
    return {"config_hash": config_hash(cfg), "data_fingerprint": fingerprint or data_fingerprint(cfg.data),
            "code_version": code_version()}


def _configured_data(data: DictConfig):
    d = OmegaConf.to_container(data, resolve=True)
    check_root(d)
    return load_data(d["root"], d["task"], d.get("cache_dir"), d.get("use_cache", True), d.get("synthetic"),
                     d.get("max_bad_fraction", 0.05), d.get("source", "synthetic"), d.get("table"))


def _sweep_values(what: str):
    """A resolver for a sweep over folds (conf/sweep/: louo, loso, folds): its cv.fold values on the configured
    data (surgformer/data/folds.py)."""
    def resolve(data: DictConfig, cv: DictConfig | None = None) -> str:
        c = OmegaConf.to_container(cv, resolve=True) if cv is not None else {}
        return folds.sweep_values(what, _configured_data(data).trials, c)
    return resolve


louo_users, loso_trials, cv_folds = (_sweep_values(w) for w in ("louo", "loso", "folds"))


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


def job_dir(name: str, limit: int = 200) -> str:
    """Resolver for sweep job folders: the job's overrides (`task=..,model.N=..,cv.fold=..`), shortened with a
    hash past `limit` characters, below the file-name limit (the full list is in the job's .hydra/overrides.yaml).
    A path in an override (data.root=/a/b) keeps one folder level: its slashes become '_'."""
    name = name.replace("/", "_")
    if len(name) <= limit:
        return name or "defaults"
    return f"{name[:limit - 20]}..{hashlib.sha1(name.encode()).hexdigest()[:8]}"


def divisors(d: int) -> str:
    """Resolver for head-count grids: the head counts that divide a model width."""
    return ",".join(str(k) for k in range(1, int(d) + 1) if int(d) % k == 0)


RESOLVERS = {"louo_users": louo_users, "loso_trials": loso_trials, "cv_folds": cv_folds, "unique_dir": unique_dir,
             "divisors": divisors, "job_dir": job_dir, "input_width": input_width,
             "sum": lambda *xs: sum(int(x) for x in xs)}


def register_resolvers() -> None:
    """The resolvers conf/ uses and each task's options (the config group `options`, from the task's dataclass:
    conf/task/<task>.yaml composes `/options@task.options: <task>`); called by the entry point (and by anything
    composing configs itself)."""
    from hydra.core.config_store import ConfigStore

    for name, fn in RESOLVERS.items():
        if not OmegaConf.has_resolver(name):  # input_width reads the data node: never a stale cached width
            OmegaConf.register_new_resolver(name, fn, use_cache=name != "input_width")
    for name, task in TASKS.items():
        ConfigStore.instance().store(group="options", name=name, node=task.OPTIONS().as_dict())


__all__ = ["check_config", "check_root", "code_version", "config_hash", "data_fingerprint", "documented_default",
           "implied_model", "register_resolvers", "reuse_key", "task_options"]


def _defaults(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return [d for d in OmegaConf.to_container(OmegaConf.load(path)).get("defaults", []) if isinstance(d, dict)]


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
    task = task or next(d["task"] for d in _defaults(conf / "train.yaml") if "task" in d)
    defaults = _defaults(conf / "task" / f"{task}.yaml")
    default = next((d["override /model"] for d in defaults if "override /model" in d), "transformer")
    own = MODELS.get(default, Transformer).KEYS
    if all(k in own for k in keys) or not all(k in Transformer.KEYS for k in keys):
        return args
    print(f"surgformer: model.{next(k for k in keys if k not in own)} is a key of the paper's Transformer, not of "
          f"{task}'s default model {default}: model=transformer", file=sys.stderr)
    at = next(i for i, a in enumerate(args) if a.startswith("model."))  # among the overrides: argparse keeps them
    return [*args[:at], "model=transformer", *args[at:]]
