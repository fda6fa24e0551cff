"""Trivial baselines on exactly the test windows a run uses, so every metrics.json carries its yardstick.

gesture_recog: majority class of the training frames; previous frame (label i from the true label i-1: this
               is what the teacher-forced decoder is shown, so it bounds teacher-forced accuracy, not end-to-end).
gesture_pred:  majority class; previous gesture (the last observed current gesture held for T_pred).
traj_pred:     constant position (last observed position held) and constant velocity (last step extrapolated).
"""

from __future__ import annotations

import numpy as np
import torch

from surgformer.tasks import AXES, TrajectoryPrediction


def window_indices(dm, part: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    s, starts = dm.spec, getattr(dm.split, part)
    obs = starts[:, None] + s.past + np.arange(s.obs)
    fut = starts[:, None] + s.past + s.obs + np.arange(s.pred)
    return starts, obs, fut


def gesture_baselines(dm, task: str) -> dict[str, float]:
    labels = dm.seqs.labels
    majority = int(np.bincount(labels[dm.split_frames("train")]).argmax())
    starts, obs, fut = window_indices(dm, "test")
    if task == "gesture_recog":
        target = labels[obs]
        prev = labels[obs - 1]  # the previous frame's true label
        return {"baseline/majority/acc": float((target == majority).mean()),
                "baseline/previous_frame_teacher_forced/acc": float((prev == target).mean())}
    target = labels[fut]
    last = labels[obs[:, -1]][:, None]
    return {"baseline/majority/acc": float((target == majority).mean()),
            "baseline/previous_gesture/acc": float((last == target).mean())}


def trajectory_baselines(dm) -> dict[str, float]:
    pos = torch.from_numpy(dm.seqs.pos).double()  # mm, not normalised
    starts, obs, fut = window_indices(dm, "test")
    true = pos[fut[:, -1]]
    last, before = pos[obs[:, -1]], pos[obs[:, -2]]
    out = {}
    for name, pred in (("constant_position", last), ("constant_velocity", last + dm.spec.pred * (last - before))):
        err = TrajectoryPrediction.with_distance(pred) - TrajectoryPrediction.with_distance(true)
        for metric, values in (("rmse", err.pow(2).mean(0).sqrt()), ("mae", err.abs().mean(0))):
            out.update({f"baseline/{name}/{metric}_{a}": float(v) for a, v in zip(AXES, values)})
            out[f"baseline/{name}/{metric}_d"] = float(values[[3, 7]].mean())
    return out


def baselines(dm, task: str) -> dict[str, float]:
    return trajectory_baselines(dm) if task == "traj_pred" else gesture_baselines(dm, task)


def main(argv=None) -> None:
    """`python -m surgformer.baselines [--root R --task T --arm A]`: every task's trivial baselines on every
    LOUO fold (no training), mean over folds; the embedded synthetic data by default."""
    import argparse

    from surgformer.data.datamodule import WindowDataModule, load_data
    from surgformer.tasks import TASKS

    p = argparse.ArgumentParser(prog="python -m surgformer.baselines", description=main.__doc__)
    p.add_argument("--root", default=None, help="JIGSAWS root; default: the synthetic data")
    p.add_argument("--task", default="Suturing")
    p.add_argument("--arm", default="psm")
    a = p.parse_args(argv)
    users = load_data(a.root, a.task).users
    for name, cls in TASKS.items():
        hz = 30 if name == "gesture_recog" else 10
        per_fold = []
        for u in users:
            dm = WindowDataModule(cls.window(hz, 1.0, 1.0), root=a.root, task=a.task, arm=a.arm, hz=hz,
                                  cv={"name": "louo", "fold": u, "val_frac": 0.0})
            dm.setup()
            per_fold.append(baselines(dm, name))
        keys = [k for k in per_fold[0] if k.endswith(("/acc", "/mae_d", "/rmse_d"))]
        print(f"{name} ({hz} Hz, {len(users)} LOUO folds): " + ", ".join(
            f"{k.removeprefix('baseline/')} {np.mean([f[k] for f in per_fold]):.4f}" for k in keys))


if __name__ == "__main__":
    main()
