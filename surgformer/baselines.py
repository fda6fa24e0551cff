"""`python -m surgformer.baselines [--root R --task T --arm A]`: every task's trivial baselines on every LOUO
fold (no training), mean over folds; the embedded synthetic data by default. Each task defines its own
(TaskModule.baselines), computed on exactly its test windows, so every metrics.json carries them too."""

from __future__ import annotations

import argparse

import numpy as np

from surgformer.data.datamodule import load_data
from surgformer.paper import paper_hz
from surgformer.regimes import TASKS, make_module


def fold_baselines(task: str, root: str | None, data_task: str, arm: str, fold: str) -> dict[str, float]:
    hz = paper_hz(task)
    module = make_module(task, model={}, hz=hz, arm=arm)
    dm = module.make_datamodule({"name": "louo", "fold": fold, "val_frac": 0.0}, 0, root=root, task=data_task,
                                arm=arm, hz=hz)
    dm.setup()
    module.fit_to(dm)
    return module.baselines(dm)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m surgformer.baselines", description=__doc__)
    p.add_argument("--root", default=None, help="JIGSAWS root; default: the synthetic data")
    p.add_argument("--task", default="Suturing")
    p.add_argument("--arm", default="psm")
    a = p.parse_args(argv)
    users = load_data(a.root, a.task).users
    for name in TASKS:
        per_fold = [fold_baselines(name, a.root, a.task, a.arm, u) for u in users]
        keys = [k for k in per_fold[0] if k.endswith(("/acc", "/mae_d", "/fde"))]
        print(f"{name} ({paper_hz(name)} Hz, {len(users)} LOUO folds): " + ", ".join(
            f"{k.removeprefix('baseline/')} {np.mean([f[k] for f in per_fold]):.4f}" for k in keys))


if __name__ == "__main__":
    main()
