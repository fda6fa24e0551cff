"""Shared fixtures. Real-data tests read ../shared/data/jigsaws and skip with a reason where it is absent."""

from __future__ import annotations

import atexit
import os
import runpy
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir


def pytest_configure(config):
    """What train.py does before composing (the tests compose configs themselves): in the processes that collect
    and run tests only, so that `make test`'s controller, which runs none, does not import torch and Lightning."""
    controller = bool(getattr(config.option, "numprocesses", None)) and "PYTEST_XDIST_WORKER" not in os.environ
    if not controller:
        from surgformer.config import register_resolvers

        register_resolvers()


def _yaml_parsed_once():
    """The tests compose configs hundreds of times, and Hydra parses each YAML file of conf/ anew each time (a third
    of a compose): here a text is parsed once and its plain data copied, as OmegaConf.load would build it."""
    import copy

    import yaml
    from omegaconf import OmegaConf
    from omegaconf._utils import get_yaml_loader

    parsed = {}

    def load_once(file_):
        if not hasattr(file_, "read"):
            with open(os.path.abspath(file_), encoding="utf-8") as f:
                return load_once(f)
        text = file_.read()
        if text not in parsed:
            file_.seek(0)  # parsed from the file itself: a syntax error names it as before
            parsed[text] = yaml.load(file_, Loader=get_yaml_loader())
        obj = copy.deepcopy(parsed[text])
        return OmegaConf.create() if obj is None else OmegaConf.create(obj)

    OmegaConf.load = staticmethod(load_once)


_yaml_parsed_once()
if os.environ.get("PYTEST_XDIST_WORKER"):  # `make test` runs two workers on two cores: one thread each, and so
    import torch  # do the trainings they start as subprocesses (they inherit the environment)

    os.environ["OMP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data" / "jigsaws"
CONF = REPO / "conf"
# a small synthetic dataset for training tests: 8 users x 2 trials of about 12 s
TINY = ["data.synthetic.trials_per_user=2", "data.synthetic.max_seconds=12"]
# each task's one-second-window Transformer (the tasks' defaults are whole-trial models)
WINDOW = {"gesture_recog": "window_recog", "gesture_pred": "window_pred", "traj_pred": "window_traj"}


@pytest.fixture(scope="session", autouse=True)
def _cache(tmp_path_factory):
    """Every test run parses and generates into its own cache, never the user's ~/.cache; `make test`'s two workers
    share it (its entries are written atomically), so a file is parsed and a dataset generated once a run."""
    mp = pytest.MonkeyPatch()
    if os.environ.get("PYTEST_XDIST_WORKER"):  # the workers' temporary folders are popen-gw<N> in one folder
        cache = tmp_path_factory.getbasetemp().parent / "cache"
        cache.mkdir(exist_ok=True)
    else:
        cache = tmp_path_factory.mktemp("cache")
    mp.setenv("SURGFORMER_CACHE", str(cache))
    yield
    mp.undo()


@pytest.fixture(scope="session")
def shared_root() -> Path:
    if not (SHARED / "Knot_Tying").is_dir():
        pytest.skip(f"real JIGSAWS copy not found at {SHARED} (only present on the project's machines)")
    return SHARED


@pytest.fixture(scope="session")
def synthetic_root(_cache) -> Path:
    """The embedded synthetic Suturing (8 users x 5 trials), in this run's cache: the very folder a data module with
    no data.root reads, so it is generated once per worker. Tests read it; a test that edits files copies them."""
    from surgformer.data.synthetic import ensure_synthetic

    return ensure_synthetic(os.environ["SURGFORMER_CACHE"], task="Suturing")


def first_trial(synthetic_root: Path, seconds: float = 40.0):
    """The first synthetic trial (Suturing_B001, 110 s) cut to its first `seconds`: 8 gesture changes, many times
    the receptive field of every test model; a streaming test steps through it frame by frame in Python."""
    import dataclasses

    from surgformer.data.jigsaws import load_task

    t = load_task(synthetic_root, "Suturing").trials[0]
    n = int(seconds * 30)
    return dataclasses.replace(t, kinematics=t.kinematics[:n], labels=t.labels[:n])


@pytest.fixture
def task_copy(tmp_path, synthetic_root):
    """A writable copy of a few trials in the JIGSAWS layout, from the real Knot_Tying data when present,
    else from the synthetic data. Returns (root, task, [trial names])."""
    if (SHARED / "Knot_Tying").is_dir():
        src_root, task, names = SHARED, "Knot_Tying", ["Knot_Tying_B001", "Knot_Tying_C001", "Knot_Tying_D001"]
    else:
        src_root, task, names = synthetic_root, "Suturing", ["Suturing_B001", "Suturing_C001", "Suturing_D001"]
    for sub in ("kinematics/AllGestures", "transcriptions"):
        (tmp_path / task / sub).mkdir(parents=True)
        for n in names:
            shutil.copy(src_root / task / sub / f"{n}.txt", tmp_path / task / sub / f"{n}.txt")
    return tmp_path, task, names


def set_value(path: Path, row: int, col: int, token: str) -> None:
    """Write `token` into a whitespace-separated kinematics file at 0-based row `row`, column `col`."""
    lines = path.read_text().splitlines()
    values = lines[row].split()
    values[col] = token
    lines[row] = " ".join(values)
    path.write_text("\n".join(lines) + "\n")


def compose_cfg(*overrides: str, output_dir: Path | None = None):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("train", overrides=list(overrides), return_hydra_config=False)
    from omegaconf import OmegaConf

    OmegaConf.set_struct(cfg, False)
    if output_dir is not None:
        cfg.paths.output_dir = str(output_dir)
    return cfg


def run_python(args, cwd=REPO, env=None, timeout=900) -> subprocess.CompletedProcess:
    """`python SCRIPT ARGS` (`args[0]` a script path, relative to `cwd`) as `subprocess.run(..., capture_output=True)`
    does it: its own process, exit status, stdout and stderr; but forked from this test process, whose torch,
    Lightning and Hydra are imported already (5 of the 6 seconds a fresh interpreter takes for a tiny training).
    Launchers that start interpreters of their own (joblib, submitit, DDP) still do. Where this process runs torch
    on several threads a fork is not safe: then it is a plain subprocess. train.py's own imports are checked in a
    fresh interpreter by the DDP sweep's second rank (test_sweeps.py), which Lightning starts as `python train.py`."""
    proc = start_python(args, cwd, env)
    out, err = proc.communicate(timeout=timeout)
    return subprocess.CompletedProcess(args, proc.returncode, out, err)


class Forked:
    """A script run as __main__ in a child forked from this process (start_python): poll, send_signal and
    communicate as a subprocess.Popen's, its stdout and stderr read when it has ended."""

    def __init__(self, pid: int, out, err):
        self.pid, self.out, self.err, self.returncode = pid, out, err, None

    def poll(self) -> int | None:
        if self.returncode is None and (done := os.waitpid(self.pid, os.WNOHANG))[0]:
            self.returncode = os.waitstatus_to_exitcode(done[1])
        return self.returncode

    def send_signal(self, sig: int) -> None:
        os.kill(self.pid, sig)

    def communicate(self, timeout: float = 900) -> tuple[str, str]:
        deadline = time.monotonic() + timeout
        while self.poll() is None:
            if time.monotonic() > deadline:
                os.kill(self.pid, signal.SIGKILL)
                os.waitpid(self.pid, 0)
                raise subprocess.TimeoutExpired(str(self.pid), timeout)
            time.sleep(0.05)
        texts = []
        for f in (self.out, self.err):
            f.seek(0)
            texts.append(f.read().decode(errors="replace"))
            f.close()
        return texts[0], texts[1]


def start_python(args, cwd=REPO, env=None) -> Forked | subprocess.Popen:
    """run_python's process, started and not waited for."""
    import torch

    env = {**os.environ, **(env or {})}
    if torch.get_num_threads() > 1:
        return subprocess.Popen([sys.executable, *map(str, args)], cwd=cwd, env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
    script = str(Path(cwd, args[0]))
    out, err = tempfile.TemporaryFile(), tempfile.TemporaryFile()
    sys.stdout.flush()
    sys.stderr.flush()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # Python 3.12+: forking a process with threads
        pid = os.fork()
    if pid:
        return Forked(pid, out, err)
    code = 1  # the child: runs the script as __main__ and never returns into pytest
    try:
        os.dup2(out.fileno(), 1)
        os.dup2(err.fileno(), 2)
        sys.stdout, sys.stderr = open(1, "w", closefd=False), open(2, "w", closefd=False)
        sys.stdin = open(os.devnull)
        os.chdir(cwd)
        os.environ.clear()
        os.environ.update(env)
        sys.argv = [script, *map(str, args[1:])]
        sys.path[0:0] = [str(Path(script).parent)]
        atexit._clear()  # pytest's exit handlers are not the script's
        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a fresh interpreter's handlers
        signal.signal(signal.SIGINT, signal.default_int_handler)
        import logging

        from hydra.core.global_hydra import GlobalHydra

        GlobalHydra.instance().clear()
        root = logging.getLogger()
        for h in root.handlers[:]:  # pytest's capture handlers: a fresh interpreter has none
            root.removeHandler(h)
        for lg in [root, *logging.Logger.manager.loggerDict.values()]:  # libraries' own console handlers
            for h in getattr(lg, "handlers", []):  # (Lightning's), made on import: onto the new stderr
                if type(h) is logging.StreamHandler:
                    h.setStream(sys.stderr)
        runpy.run_path(script, run_name="__main__")
        code = 0
    except SystemExit as e:
        if isinstance(e.code, str):
            print(e.code, file=sys.stderr)
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:
        traceback.print_exc()
    finally:
        try:
            atexit._run_exitfuncs()
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


def pytest_collection_modifyitems(items):
    """`make test` spreads single tests over its two workers (--dist loadgroup); the tests that share a module's
    trained fixture stay on one worker, so each fixture trains once."""
    for item in items:
        defs = getattr(item, "_fixtureinfo", None)
        shared = [name for name, fds in (defs.name2fixturedefs.items() if defs else [])
                  if fds and fds[-1].scope == "module"]
        if shared:
            item.add_marker(pytest.mark.xdist_group(f"{item.module.__name__}:{shared[0]}"))
    # the long ones (sweeps, end-to-end trainings) first, so the quick ones fill the workers' last minutes; a
    # group's tests stay together (its module fixture is set up once)
    group = {it: (m.args[0] if (m := it.get_closest_marker("xdist_group")) else it.nodeid) for it in items}
    first, slow = {}, set()
    for i, it in enumerate(items):
        first.setdefault(group[it], i)
        if it.get_closest_marker("slow"):
            slow.add(group[it])
    longest = ("test_sweeps", "test_faults")  # subprocess sweeps: the long poles
    items.sort(key=lambda it: (group[it] not in slow, it.module.__name__.split(".")[-1] not in longest,
                               first[group[it]]))
