"""The LightningDataModule that every task uses, parametrised by the task's window (`WindowSpec`)."""

from __future__ import annotations

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader

from surgformer.data.jigsaws import DataError, TaskData, default_cache_dir, load_task
from surgformer.data.synthetic import ensure_synthetic
from surgformer.data.windows import (
    EpochSampler,
    Normalizer,
    Sequences,
    WindowDataset,
    WindowSpec,
    holdout_split,
    leave_out_split,
)


def _identity(batch):
    return batch


def load_data(root: str | None, task: str, cache_dir: str | None = None, use_cache: bool = True,
              synthetic: dict | None = None, max_bad_fraction: float = 0.05) -> TaskData:
    """The configured JIGSAWS folder, or the embedded synthetic JIGSAWS when `root` is None."""
    cache = cache_dir or default_cache_dir()
    if root is None:
        root = ensure_synthetic(cache, task=task, **(synthetic or {}))
    return load_task(root, task, cache_dir=cache, use_cache=use_cache, max_bad_fraction=max_bad_fraction)


class WindowDataModule(L.LightningDataModule):
    def __init__(self, spec: WindowSpec, root: str | None = None, task: str = "Suturing", arm: str = "mtm",
                 hz: int = 30, batch_size: int = 64, num_workers: int = 0, cache_dir: str | None = None,
                 use_cache: bool = True, synthetic: dict | None = None, max_bad_fraction: float = 0.05,
                 cv: dict | None = None, seed: int = 0, **_ignored):
        super().__init__()
        self.spec, self.root, self.task, self.arm, self.hz = spec, root, task, arm, hz
        self.batch_size, self.num_workers, self.seed = batch_size, num_workers, seed
        self.load_kw = dict(cache_dir=cache_dir, use_cache=use_cache, synthetic=synthetic,
                            max_bad_fraction=max_bad_fraction)
        self.cv = dict(cv or {"name": "louo", "fold": "B", "val_frac": 0.1})
        self.data: TaskData | None = None

    def setup(self, stage: str | None = None) -> None:
        if self.data is not None:
            return  # idempotent: Lightning calls setup for fit and again for test
        self.data = load_data(self.root, self.task, **self.load_kw)
        seqs = self.seqs = Sequences.from_trials(self.data.trials, self.arm, self.hz)
        cv = self.cv
        if cv["name"] in ("louo", "loso"):
            self.split = leave_out_split(seqs, self.spec, "user" if cv["name"] == "louo" else "trial",
                                         str(cv["fold"]), cv.get("val_frac", 0.0), self.seed)
        elif cv["name"] == "holdout":
            self.split = holdout_split(seqs, self.spec, cv.get("train_frac", 0.7), cv.get("val_frac", 0.0),
                                       self.seed)
        else:
            raise DataError(f"cv.name must be 'louo', 'loso' or 'holdout', got {cv['name']!r}")
        for part in ("train", "test"):
            if len(getattr(self.split, part)) == 0:
                raise DataError(f"{self.split.description}: no {part} window of {self.spec.span} samples at "
                                f"{self.hz} Hz (trials too short?)")
        frames = seqs.covered(self.split.train, self.spec.span)
        self.feat_norm = Normalizer.fit(seqs.feats[frames])
        self.pos_norm = Normalizer.fit(seqs.pos[frames])
        feats = torch.from_numpy(self.feat_norm(seqs.feats))
        pos = torch.from_numpy(self.pos_norm(seqs.pos))
        labels = torch.from_numpy(seqs.labels)
        self.sets = {part: WindowDataset(feats, pos, labels, seqs, getattr(self.split, part), self.spec)
                     for part in ("train", "val", "test")}

    @property
    def sizes(self) -> dict[str, int]:
        return {part: len(ds) for part, ds in self.sets.items()}

    def _loader(self, part: str, shuffle: bool) -> DataLoader:
        ds = self.sets[part]
        return DataLoader(ds, batch_size=self.batch_size, sampler=EpochSampler(len(ds), self.seed, shuffle),
                          collate_fn=_identity, num_workers=self.num_workers,
                          persistent_workers=self.num_workers > 0)

    def train_dataloader(self):
        return self._loader("train", True)

    def val_dataloader(self):
        return self._loader("val", False) if len(self.sets["val"]) else []

    def test_dataloader(self):
        return self._loader("test", False)

    def split_frames(self, part: str) -> np.ndarray:
        return self.seqs.covered(getattr(self.split, part), self.spec.span)

    @property
    def description(self) -> str:
        return self.split.description


__all__ = ["WindowDataModule", "load_data"]
