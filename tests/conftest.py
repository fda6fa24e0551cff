"""Shared fixtures. Real-data tests read ../shared/data/jigsaws and skip with a reason where it is absent."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from surgformer.config import register_resolvers

register_resolvers()  # what train.py does before composing: the tests compose configs themselves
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
    """Every test run parses and generates into its own cache, never the user's ~/.cache."""
    mp = pytest.MonkeyPatch()
    mp.setenv("SURGFORMER_CACHE", str(tmp_path_factory.mktemp("cache")))
    yield
    mp.undo()


@pytest.fixture(scope="session")
def shared_root() -> Path:
    if not (SHARED / "Knot_Tying").is_dir():
        pytest.skip(f"real JIGSAWS copy not found at {SHARED} (only present on the project's machines)")
    return SHARED


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory) -> Path:
    from surgformer.data.synthetic import write_synthetic

    return write_synthetic(tmp_path_factory.mktemp("synthetic"), seed=0)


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


def compose_cfg(*overrides: str, output_dir: Path | None = None):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("train", overrides=list(overrides), return_hydra_config=False)
    from omegaconf import OmegaConf

    OmegaConf.set_struct(cfg, False)
    if output_dir is not None:
        cfg.paths.output_dir = str(output_dir)
    return cfg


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
