"""What the data is, whatever file it came from: the 19 columns of a body (positions in metres), JIGSAWS's 76 (four
manipulators; surgformer/data/channels.py: any layout), and the types every reader returns (`Trial`, `TaskData`,
`Issue`, `DataError`)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

N_COLS = 76
FLOAT32_MAX = float(np.finfo(np.float32).max)
N_CLASSES = 16  # 0 = frame in no transcription segment, 1..15 = G1..G15
GESTURE_NAMES = tuple(f"G{k}" for k in range(N_CLASSES))  # each class's name where a dataset gives none
M_TO_MM = 1000.0  # positions are stored in metres; every position the project shows or predicts is in mm
# the 19 columns of one body (0-based within it), by what they hold (surgformer/data/channels.py: the layout)
FIELDS = {"pos": range(0, 3), "rot": range(3, 12), "vel": range(12, 15), "angvel": range(15, 18), "grip": range(18, 19)}
# the largest magnitude a reading of each field can physically have (positions in metres, rotation matrix entries,
# m/s, rad/s, gripper rad): a value beyond is a corrupted reading, repaired or refused like NaN
COPY_TOLERANCE = 1e-3  # TaskData.copies: two recordings this close in every column are one
PLAUSIBLE = {"pos": 10.0, "rot": 1.5, "vel": 100.0, "angvel": 1000.0, "grip": 100.0, "euler": 1e4}


class DataError(ValueError):
    """Input that cannot be used, with the file (and line) it comes from."""


@dataclass(frozen=True)
class Issue:
    path: str
    line: int | None  # 1-based, None for a whole-file issue
    message: str
    action: str  # "skipped" (file/trial/line left out), "repaired", "note"

    def __str__(self) -> str:
        where = f"{self.path}:{self.line}" if self.line else self.path
        return f"{where}: {self.message} [{self.action}]"


@dataclass
class Trial:
    task: str
    user: str
    number: int
    kinematics: np.ndarray  # float32 [frames, layout width]: JIGSAWS's 76 columns, or a table's bodies and channels
    labels: np.ndarray | None  # int64 [frames] in 0..15; None when there is no transcription
    skill: str | None = None
    grs: int | None = None
    stem: str | None = None  # a recording's file name (data=table); JIGSAWS names are <task>_<user><number>
    fields: dict = field(default_factory=dict)  # the file name's other fields (data.table.pattern's)

    @property
    def name(self) -> str:
        return self.stem or f"{self.task}_{self.user}{self.number:03d}"

    def __len__(self) -> int:
        return len(self.kinematics)



@dataclass
class TaskData:
    root: Path
    task: str
    trials: list[Trial]  # labelled, usable trials
    unlabelled: list[Trial] = field(default_factory=list)
    issues: list[Issue] = field(default_factory=list)
    official_folds: dict[str, str] = field(default_factory=dict)  # trial name -> user letter of its Test fold
    layout: object = None  # the kinematics columns' bodies and channels (data.channels.Layout); None: JIGSAWS's 76
    class_names: list[str] | None = None  # each class's name as the dataset writes it (None: G0..G15)

    @property
    def users(self) -> list[str]:
        return sorted({t.user for t in self.trials})

    @cached_property  # asked by the reader (a note) and by every split (the refusal): worked out once
    def copies(self) -> list[list[str]]:
        """Groups of trials that are one recording under several names, by name: identical kinematics, or the same
        number of frames with every column within COPY_TOLERANCE of its spread (RMS difference over the column's
        standard deviation: a copy re-saved with fewer digits, a value edited, a little noise added)."""
        by = {}
        for i, t in enumerate(self.trials):
            by.setdefault(len(t.kinematics), []).append(i)
        groups = {i: {i} for i in range(len(self.trials))}
        for same in (ix for ix in by.values() if len(ix) > 1):
            for a, i in enumerate(same):
                x = self.trials[i].kinematics
                scale = x.std(0) + 1e-12
                for j in same[a + 1:]:
                    d = np.sqrt(np.mean((x - self.trials[j].kinematics) ** 2, 0)) / scale
                    if np.all(d <= COPY_TOLERANCE):
                        merged = groups[i] | groups[j]
                        for k in merged:
                            groups[k] = merged
        unique = {id(g): sorted(g) for g in groups.values() if len(g) > 1}
        return [[self.trials[k].name for k in g] for g in sorted(unique.values())]

    def summary(self) -> str:
        per_user = Counter(t.user for t in self.trials)
        frames = sum(len(t) for t in self.trials)
        gestures = Counter()
        for t in self.trials:
            gestures.update(np.bincount(t.labels, minlength=N_CLASSES).nonzero()[0].tolist())
        name = (self.class_names or ["G0(unannotated)", *GESTURE_NAMES[1:]]).__getitem__
        lines = [
            f"{self.task} at {self.root}",
            f"labelled trials used: {len(self.trials)} from {len(per_user)} users, {frames} frames",
            "  per user: " + ", ".join(f"{u}={n}" for u, n in sorted(per_user.items())),
            "  gestures present (trials): "
            + ", ".join(f"{name(g)}={n}" for g, n in sorted(gestures.items())),
        ]
        if self.unlabelled:
            lines.append("unlabelled trials (no transcription, not used for supervised tasks): "
                         + ", ".join(t.name for t in self.unlabelled))
        if self.official_folds:
            lines.append(f"official UserOut split: {len(set(self.official_folds.values()))} folds checked")
        by_action = {a: [i for i in self.issues if i.action == a] for a in ("skipped", "repaired", "note")}
        for action, issues in by_action.items():
            if issues:
                lines.append(f"{action} ({len(issues)}):")
                lines += [f"  {i}" for i in issues]
        return "\n".join(lines)

