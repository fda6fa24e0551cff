"""What the two gesture tasks share: whole-trial labels and their plots, the majority baseline, segmental
metrics' names, and how labels at the model's rate become 30 Hz frames and window accuracies."""

from __future__ import annotations

import json

import numpy as np

from surgformer import plots
from surgformer.files import atomic_write_text
from surgformer.tasks.base import TaskModule

SEGMENTAL = ("frame_acc", "edit", "f1@10", "f1@25", "f1@50")


def hold(labels: np.ndarray, step: int, n: int) -> np.ndarray:
    """Labels at the model's rate -> n frames at the release's 30 Hz: each output held until the next kept
    frame (sample k is frame k*step)."""
    return np.repeat(labels, step)[:n]


def window_accuracy(correct: np.ndarray, past: int, obs: int) -> tuple[float, int]:
    """Mean over every window (`past` + `obs` frames, stride 1) of the fraction of its `obs` frames that are
    right, and the number of windows: the paper's window accuracy from per-frame labels."""
    n = len(correct) - past - obs + 1
    if n <= 0:
        return float("nan"), 0
    c = np.concatenate([[0], np.cumsum(correct)])
    starts = np.arange(n) + past
    return float(((c[starts + obs] - c[starts]) / obs).mean()), n


class GestureTask(TaskModule):
    def segmental_headline(self) -> list[str]:
        return [f"test/trial/{mode}/{k}" for mode in ("online", "offline") for k in SEGMENTAL]

    def majority(self, dm) -> int:
        return int(np.bincount(dm.seqs.labels[dm.split_frames("train")], minlength=self.n_classes).argmax())

    def trial_labels(self, dm) -> dict[str, dict]:
        """{trial name: {labelling: labels [frames], ..., "ground truth": labels, "metrics": {...}, "hz"}} of the
        test trials (the regime knows how its outputs become per-trial labels)."""
        raise NotImplementedError

    def timeline_title(self) -> str:
        raise NotImplementedError

    def analyse(self, dm, out):
        trials = self.trial_labels(dm)
        rows = [tr["metrics"] for tr in trials.values()]
        metrics = {f"test/trial/{k}": float(np.nanmean([r[k] for r in rows])) for k in rows[0]} if rows else {}
        what = self.timeline_title()
        figures = {}
        for name, tr in trials.items():
            shown = {k: v for k, v in tr.items() if k not in ("metrics", "hz")}
            figures[f"test/{self.NAME}_{name}"] = plots.gesture_timeline(shown, tr["hz"], f"{name}: {what}",
                                                                        self.class_names)
        atomic_write_text(out / "trials.json", json.dumps({n: tr["metrics"] for n, tr in trials.items()}, indent=2))
        return metrics, figures
