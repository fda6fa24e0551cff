"""The LightningDataModules every task uses: stride-1 windows (window models) or whole trials (whole-trial
models), on the same reader, folds, validation trials and normalisation (fitted on the training split only).
The task picks one (TaskModule.make_datamodule) and parametrises it by its window (`WindowSpec`)."""

from __future__ import annotations

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader

from surgformer.data import folds
from surgformer.data.cache import default_cache_dir
from surgformer.data.channels import JIGSAWS, Inputs
from surgformer.data.jigsaws import load_task
from surgformer.data.outliers import repair_far
from surgformer.data.schema import DataError, TaskData
from surgformer.data.synthetic import ensure_synthetic
from surgformer.data.table import load_table
from surgformer.data.table_map import TableSpec
from surgformer.data.trials import Augment, Columns, TrialDataset
from surgformer.data.windows import (
    EpochSampler,
    Normalizer,
    Sequences,
    Split,
    TrialSplit,
    WindowDataset,
    WindowSpec,
    holdout_split,
    listed_split,
    trial_split,
)


def _identity(batch):
    return batch


POOL_MODES = ("joint", "finetune")


def task_columns(pool, task_input: bool) -> int:
    """Task-indicator columns after the kinematics (data.task_input with data.pool): one per task, the target's
    first; none for one task (today's inputs)."""
    return 1 + len(pool) if task_input and pool else 0


def pool_list(pool) -> list[str]:
    """data.pool as a list of task names (null: none; one name on the command line: that one)."""
    pool = [] if pool is None else [pool] if isinstance(pool, str) else list(pool)
    if not all(isinstance(p, str) and p for p in pool):
        raise DataError(f"data.pool must be a list of task names (e.g. [Needle_Passing]), got {pool!r}")
    return pool


def inputs_of(data: dict) -> Inputs:
    """What a model reads of a data config's recordings (their layout: a table's column map, else JIGSAWS's)."""
    layout = TableSpec.from_config(data.get("table")).layout if data.get("source") == "table" else JIGSAWS
    return Inputs(layout, data.get("arm", "mtm"), data.get("features", "group"), data.get("bodies"), data.get("track"))


def input_width(data) -> int:
    """What a model reads per frame (`data`: a data config): the kinematics columns plus the task indicator."""
    if not isinstance(data, dict):  # the config node of a resolver, ${input_width:${data}}
        from omegaconf import OmegaConf

        data = OmegaConf.to_container(data, resolve=True)
    return inputs_of(data).width + task_columns(pool_list(data.get("pool")), data.get("task_input", False))


def load_data(root: str | None, task: str, cache_dir: str | None = None, use_cache: bool = True,
              synthetic: dict | None = None, max_bad_fraction: float = 0.05, source: str = "synthetic",
              table: dict | None = None) -> TaskData:
    """The configured JIGSAWS folder, a folder of recordings in another layout (source table: `table` is its
    column map), or the embedded synthetic JIGSAWS when `root` is None."""
    cache = cache_dir or default_cache_dir()
    if source == "table":
        if root is None:
            raise DataError("data=table needs data.root=/path/to/recordings (a folder of CSV or Parquet files)")
        return load_table(root, task, table, cache_dir=cache, use_cache=use_cache, max_bad_fraction=max_bad_fraction)
    if root is None:
        root = ensure_synthetic(cache, task=task, **(synthetic or {}))
    return load_task(root, task, cache_dir=cache, use_cache=use_cache, max_bad_fraction=max_bad_fraction)


class WindowDataModule(L.LightningDataModule):
    def __init__(self, spec: WindowSpec, root: str | None = None, task: str = "Suturing", arm: str = "mtm",
                 hz: int = 30, batch_size: int = 64, num_workers: int = 0, cache_dir: str | None = None,
                 use_cache: bool = True, synthetic: dict | None = None, max_bad_fraction: float = 0.05,
                 cv: dict | None = None, seed: int = 0, features: str | list = "group", source: str = "synthetic",
                 table: dict | None = None, pool: list[str] | None = None, pool_mode: str = "joint",
                 finetune_frac: float = 0.3, task_input: bool = False, bodies: list | None = None,
                 track: list | None = None):
        super().__init__()
        # data.pool: other tasks' trials join training (the test user's never); pool_mode=finetune trains the last
        # finetune_frac of the epochs on the target task alone; task_input adds a task indicator per frame
        self.pool = pool_list(pool)
        if task in self.pool or len(set(self.pool)) < len(self.pool):
            raise DataError(f"data.pool={self.pool}: each pooled task once, none the target task data.task={task}")
        if pool_mode not in POOL_MODES:
            raise DataError(f"data.pool_mode must be one of {', '.join(POOL_MODES)}, got {pool_mode!r}")
        if self.pool and source == "table":
            raise DataError("data.pool reads other task folders of a JIGSAWS layout (data=jigsaws or synthetic), "
                            "not data=table")
        self.pool_mode, self.finetune_frac = pool_mode, float(finetune_frac)
        self.n_task_cols = task_columns(self.pool, task_input)
        self.spec, self.root, self.task, self.arm, self.hz = spec, root, task, arm, hz
        self.batch_size, self.num_workers, self.seed = batch_size, num_workers, seed
        self.load_kw = dict(cache_dir=cache_dir, use_cache=use_cache, synthetic=synthetic,
                            max_bad_fraction=max_bad_fraction, source=source, table=table)
        # data=table: the column map a checkpoint keeps, so annotate and stream read new recordings alike
        self.layout = TableSpec.from_config(table).as_dict() if source == "table" else None
        # what the models read of the recordings (data.arm, features, bodies, track), checked before a file is read
        self.inputs = inputs_of({"source": source, "table": self.layout, "arm": arm, "features": features,
                                 "bodies": bodies, "track": track})
        self.cv = dict(cv or {"name": "louo", "fold": "B", "val_frac": 0.1})
        self.data: TaskData | None = None

    def setup(self, stage: str | None = None) -> None:
        if self.data is not None:
            return  # idempotent: Lightning calls setup for fit and again for test
        self.data = load_data(self.root, self.task, **self.load_kw)
        if self.layout is not None and self.layout.get("gestures") == "auto":  # read from the label tables
            self.layout = {**self.layout, "gestures": self.data.class_names[1:]}
        self.pooled = {p: load_data(self.root, p, **self.load_kw) for p in self.pool}  # the target's data stays .data
        for d in self.pooled.values():  # what was repaired or skipped in a pooled task is said with the target's
            self.data.issues = self.data.issues + d.issues
        tasks = [self.data, *self.pooled.values()]
        self.task_of = np.concatenate([np.full(len(d.trials), j) for j, d in enumerate(tasks)]).astype(int)  # per trial
        trials = [t for d in tasks for t in d.trials]
        self.seqs = self.sequences(trials)
        self.trial_split, self.split = self.make_split()
        if self.trial_split is not None:  # readings no training trial comes near: bad rows, as the reader's NaN rows
            t = self.trial_split
            far = repair_far(trials, [*t.train, *t.val, *t.pool], self.inputs.columns,
                             self.load_kw["max_bad_fraction"])
            if far:
                self.data.issues = self.data.issues + far
                self.seqs = self.sequences(trials)  # the same lengths: the split's windows stand
        for part in ("train", "test") if self.has_test else ("train",):
            if len(getattr(self.split, part)) == 0:
                raise DataError(f"{self.split.description}: no {part} window of {self.spec.span} samples at "
                                f"{self.hz} Hz (trials too short?)")
        self.make_sets()

    def sequences(self, trials) -> Sequences:
        seqs = Sequences.from_trials(trials, self.inputs, self.hz)
        if self.n_task_cols:  # the task indicator: which task each frame is from (the target's is column 0)
            frames = np.repeat(self.task_of, np.diff(seqs.offsets))
            seqs.feats = np.concatenate([seqs.feats, np.eye(self.n_task_cols, dtype=np.float32)[frames]], 1)
        return seqs

    def refuse_copies_across(self, t: TrialSplit) -> None:
        """A recording under two names must not train the fold that tests it: DataError naming both."""
        side = {self.seqs.names[i]: part for part in ("train", "val", "test") for i in getattr(t, part)}
        for names in self.data.copies:
            parts = {side.get(n) for n in names} - {None}
            if "test" in parts and parts - {"test"}:
                raise DataError(f"{' and '.join(names)} are one recording (identical or near-identical kinematics) on "
                                f"both sides of the split ({t.description}): remove the copy from the data folder")

    def make_split(self) -> tuple[TrialSplit | None, Split]:
        seqs, cv = self.seqs, self.cv
        if cv["name"] in ("louo", "loso", "all"):
            by = {"louo": cv.get("by", "user"), "loso": "trial"}.get(cv["name"], "all")
            t = trial_split(seqs, by, str(cv.get("fold")), cv.get("val_frac", 0.0), self.seed, n=len(self.data.trials))
            self.refuse_copies_across(t)
            if self.pool:
                t.description += f"; pooled: {self.pool_description(t)}"
            split = Split(*(seqs.starts(self.spec.span, p) for p in (t.train, t.val, t.test)), t.description,
                          pool=seqs.starts(self.spec.span, t.pool))
            return t, split
        if cv["name"] in ("files", "group_kfold"):  # folds as the dataset lists them, or K groups of users
            n = len(self.data.trials)
            test, val, what = folds.members(cv, seqs.names[:n], seqs.groups(cv.get("by", "user"), n))
            t = listed_split(seqs, test, val, cv.get("val_frac", 0.0), self.seed, n, what)
            self.refuse_copies_across(t)
            return t, Split(*(seqs.starts(self.spec.span, p) for p in (t.train, t.val, t.test)), t.description,
                            pool=seqs.starts(self.spec.span, t.pool))
        if cv["name"] == "holdout":
            if self.pool:
                raise DataError("data.pool needs whole trials kept apart by user (cv=louo, loso or all), not "
                                "cv=holdout's shuffled windows")
            return None, holdout_split(seqs, self.spec, cv.get("train_frac", 0.7), cv.get("val_frac", 0.0), self.seed)
        raise DataError(f"cv.name must be 'louo', 'loso', 'files', 'group_kfold', 'holdout' or 'all', got "
                        f"{cv['name']!r}")

    def pool_trials(self, t: TrialSplit) -> dict[str, int]:
        """The training trials each task gives: the target's and, after it, each pooled task's."""
        counts = np.bincount(self.task_of[np.asarray(t.pool, dtype=int)], minlength=len(self.pool) + 1)
        return {self.task: len(t.train)} | {p: int(n) for p, n in zip(self.pool, counts[1:])}

    def pool_description(self, t: TrialSplit) -> str:
        how = self.pool_mode + (f" (last {self.finetune_frac:.0%} of the epochs on {self.task} alone)"
                                if self.pool_mode == "finetune" else "") + (", task input" if self.n_task_cols else "")
        pooled = list(self.pool_trials(t).items())[1:]
        return ", ".join(f"{p} {n} trials" for p, n in pooled) + f", {how}"

    @property
    def pool_record(self) -> dict | None:
        """What metrics.json says of the pooling: the tasks, the trials each gave, how."""
        if not self.pool:
            return None
        return {"tasks": self.pool_trials(self.trial_split), "mode": self.pool_mode,
                "finetune_frac": self.finetune_frac if self.pool_mode == "finetune" else None,
                "task_input": bool(self.n_task_cols)}

    @property
    def allowed_classes(self) -> np.ndarray | None:
        """Pooled: the gestures the target task's own training trials contain, what its outputs are limited to."""
        if not self.pool:
            return None
        frames = np.zeros(len(self.seqs.labels), dtype=bool)
        for i in self.trial_split.train:
            frames[self.seqs.rows(i)] = True
        return np.unique(self.seqs.labels[frames])

    @property
    def reload_each_epoch(self) -> bool:
        """pool_mode=finetune: the training set changes at an epoch, so the trainer asks for it every epoch."""
        return bool(self.pool) and self.pool_mode == "finetune"

    def train_part(self) -> str:
        trainer = self.trainer
        if not self.reload_each_epoch or trainer is None:
            return "train"
        switch = round(trainer.max_epochs * (1 - self.finetune_frac))
        return "train_target" if trainer.current_epoch >= switch else "train"

    def make_sets(self) -> None:
        seqs = self.seqs
        frames = seqs.covered(np.concatenate([self.split.train, self.split.pool]), self.spec.span)
        self.feat_norm = Normalizer.fit(seqs.feats[frames])
        self.pos_norm = Normalizer.fit(seqs.pos[frames])
        feats = torch.from_numpy(self.feat_norm(seqs.feats))
        pos = torch.from_numpy(self.pos_norm(seqs.pos))
        labels = torch.from_numpy(seqs.labels)
        parts = {"train": np.concatenate([self.split.train, self.split.pool]), "val": self.split.val,
                 "test": self.split.test} | ({"train_target": self.split.train} if self.reload_each_epoch else {})
        self.sets = {part: WindowDataset(feats, pos, labels, seqs, starts, self.spec) for part, starts in parts.items()}

    @property
    def sizes(self) -> dict[str, int]:
        return {part: len(ds) for part, ds in self.sets.items()}

    @property
    def has_test(self) -> bool:
        """False for a final model (cv=all): every labelled trial trained, nothing left to test on."""
        return self.cv["name"] != "all"

    def _loader(self, part: str, shuffle: bool) -> DataLoader:
        ds = self.sets[part]
        return DataLoader(ds, batch_size=self.batch_size, sampler=EpochSampler(len(ds), self.seed, shuffle),
                          collate_fn=_identity, num_workers=self.num_workers,
                          persistent_workers=self.num_workers > 0)

    def train_dataloader(self):
        return self._loader(self.train_part(), True)

    def val_dataloader(self):
        return self._loader("val", False) if len(self.sets["val"]) else []

    def test_dataloader(self):
        return self._loader("test", False)

    def split_frames(self, part: str) -> np.ndarray:
        return self.seqs.covered(getattr(self.split, part), self.spec.span)

    @property
    def description(self) -> str:
        return self.split.description

    @property
    def where(self) -> str:
        return f"{self.task} recordings in {self.root}" if self.layout else f"{self.root or 'synthetic'}/{self.task}"


class TrialDataModule(WindowDataModule):
    """Batches of `trials_per_batch` whole trials, padded and masked; in training, random crops of `crop_s`
    seconds (null: whole trials) and augmentation (`augment`: rotation, scaling, time warping; off at
    validation and test). The windows of the same trials are kept too (`split`), so baselines and scores
    cover exactly the windows the window models see."""

    def __init__(self, spec: WindowSpec, trials_per_batch: int = 4, crop_s: float | None = None,
                 augment: dict | None = None, **kw):
        super().__init__(spec, **kw)
        if trials_per_batch < 1:
            raise DataError(f"data.trials_per_batch must be >= 1, got {trials_per_batch}")
        if crop_s is not None and crop_s <= 0:
            raise DataError(f"data.crop_s must be positive seconds (or null: whole trials), got {crop_s}")
        self.trials_per_batch, self.augment = trials_per_batch, Augment(**(augment or {}))
        self.crop = None if crop_s is None else max(1, round(crop_s * self.hz))

    def make_split(self):
        if self.cv["name"] == "holdout":
            raise DataError("cv=holdout splits windows; whole-trial models need whole trials (cv=louo or cv=loso)")
        return super().make_split()

    def make_sets(self) -> None:
        seqs, t = self.seqs, self.trial_split
        frames = np.zeros(len(seqs.labels), dtype=bool)
        for i in t.train + t.pool:
            frames[seqs.rows(i)] = True
        self.feat_norm = Normalizer.fit(seqs.feats[frames])
        self.pos_norm = Normalizer.fit(seqs.pos[frames])
        cols = Columns(self.inputs.kinds)
        labels30 = [tr.labels for tr in self.data.trials]
        parts = {"train": t.train + t.pool} | ({"train_target": t.train} if self.reload_each_epoch else {})
        self.sets = {part: TrialDataset(seqs, trials, self.feat_norm, self.pos_norm, cols, self.augment, self.crop,
                                        self.seed) for part, trials in parts.items()}
        for part in ("val", "test"):
            self.sets[part] = TrialDataset(seqs, getattr(t, part), self.feat_norm, self.pos_norm, cols,
                                           labels30=labels30)

    def _loader(self, part: str, shuffle: bool) -> DataLoader:
        ds = self.sets[part]
        sampler = EpochSampler(len(ds), self.seed, shuffle, on_epoch=ds.set_epoch)
        return DataLoader(ds, batch_size=self.trials_per_batch, sampler=sampler, collate_fn=_identity,
                          num_workers=self.num_workers, persistent_workers=self.num_workers > 0)

    @property
    def sizes(self) -> dict[str, int]:
        return {part: len(ds) for part, ds in self.sets.items()} | {"test_windows": len(self.split.test)}


__all__ = ["TrialDataModule", "WindowDataModule", "input_width", "inputs_of", "load_data", "pool_list",
           "task_columns"]
