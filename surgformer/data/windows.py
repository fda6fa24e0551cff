"""Sliding windows (stride 1, never across trials), LOUO / shuffled-holdout splits and normalisation.

A window is `past + obs + pred` consecutive samples of one trial at the task's rate:
  past  frames whose label is the decoder's first input (1 for recognition: G[t]; else 0),
  obs   the observation K[t+1..t+T_obs] (and current gestures / positions),
  pred  the future G / P[t+T_obs+1..t+T_obs+T_pred] (0 for recognition).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from surgformer.data.channels import Inputs
from surgformer.data.schema import M_TO_MM, DataError, Trial
from surgformer.errors import ConfigError

RAW_HZ = 30


@dataclass(frozen=True)
class WindowSpec:
    past: int
    obs: int
    pred: int

    @property
    def span(self) -> int:
        return self.past + self.obs + self.pred

    @property
    def lead(self) -> int:
        """Samples from a window's first to its last observed one."""
        return self.past + self.obs - 1

    def last_observed(self, starts):
        """The last observed sample of the windows that start at `starts` (where a forecast is made)."""
        return starts + self.lead

    def ends(self, n: int) -> np.ndarray:
        """The last observed sample of every window of a trial of n samples, in order."""
        return np.arange(n - self.span + 1) + self.lead

    def fully_known(self, known: np.ndarray) -> np.ndarray:
        """[n] bool per sample (an estimate exists) -> [n] bool: the obs samples up to each one are all known."""
        return np.convolve(known, np.ones(self.obs), "full")[: len(known)] == self.obs


def samples(seconds: float, hz: int) -> int:
    n = round(seconds * hz)
    if n < 1 or abs(n - seconds * hz) > 1e-6:
        raise DataError(f"data.t_obs / data.t_pred: {seconds} s at data.hz={hz} Hz is not a whole, positive number "
                        "of samples")
    return n


def rate_step(hz: int) -> int:
    if hz <= 0 or RAW_HZ % hz:
        raise DataError(f"data.hz must divide the recording rate {RAW_HZ} Hz (e.g. 30, 15, 10, 5), got {hz}")
    return RAW_HZ // hz


@dataclass
class Sequences:
    """All trials of a task at one rate, concatenated (frame arrays plus per-trial offsets)."""

    feats: np.ndarray  # float32 [F, n_feat] the columns the model reads (data.Inputs)
    pos: np.ndarray  # float32 [F, 6] tooltip xyz (left, right) in mm
    labels: np.ndarray  # int64 [F]
    offsets: np.ndarray  # int64 [n_trials + 1]
    names: list[str]
    users: list[str]
    numbers: list[int]  # the trial number of each name (B003 -> 3): JIGSAWS' super trial
    fields: list[dict] | None = None  # each trial's file-name fields (condition, site, ...: data.table.pattern)

    def groups(self, by: str, n: int | None = None) -> list[str]:
        """The first n trials' (default: all) users (by="user") or file-name field `by`; a ConfigError naming cv.by
        where a trial's file name does not hold it."""
        if by == "user":
            return list(self.users[:n])
        fields = (self.fields or [{} for _ in self.names])[:n]
        if missing := [n for n, f in zip(self.names, fields) if by not in f]:
            raise ConfigError(f"cv.by={by!r}: {missing[0]} has no such field (fields come from the file name's named "
                            f"groups, data.table.pattern; this one has {', '.join(fields[0]) or 'none'})")
        return [f[by] for f in fields]

    @classmethod
    def from_trials(cls, trials: list[Trial], inputs: Inputs, hz: int) -> Sequences:
        step = rate_step(hz)  # 10 Hz keeps every 3rd frame, starting at the first
        feats = [t.kinematics[::step, inputs.columns] for t in trials]
        return cls(
            feats=np.concatenate(feats).astype(np.float32),
            pos=np.concatenate([t.kinematics[::step, inputs.position_columns] * M_TO_MM for t in trials]).astype(
                np.float32),
            labels=np.concatenate([t.labels[::step] for t in trials]),
            offsets=np.cumsum([0] + [len(f) for f in feats]),
            names=[t.name for t in trials],
            users=[t.user for t in trials],
            numbers=[t.number for t in trials],
            fields=[dict(t.fields) for t in trials],
        )

    def rows(self, i: int) -> slice:
        """Trial i's samples in the concatenated arrays."""
        return slice(int(self.offsets[i]), int(self.offsets[i + 1]))

    def length(self, i: int) -> int:
        return int(self.offsets[i + 1] - self.offsets[i])

    def trial_of(self, starts: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.offsets, starts, side="right") - 1

    def starts(self, span: int, trials=None) -> np.ndarray:
        """Global start index of every window of `span` samples inside one trial."""
        trials = range(len(self.names)) if trials is None else trials
        out = [np.arange(self.offsets[i], self.offsets[i + 1] - span + 1) for i in trials]
        return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)

    def covered(self, starts: np.ndarray, span: int) -> np.ndarray:
        """Boolean mask of the frames that any of these windows touches."""
        diff = np.zeros(len(self.labels) + 1, dtype=np.int64)
        np.add.at(diff, starts, 1)
        np.add.at(diff, starts + span, -1)
        return np.cumsum(diff[:-1]) > 0


@dataclass
class Split:
    train: np.ndarray  # window starts
    val: np.ndarray
    test: np.ndarray
    description: str
    pool: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # pooled tasks' training windows


@dataclass
class TrialSplit:
    train: list[int]  # trial indices (the target task's)
    val: list[int]
    test: list[int]
    description: str
    pool: list[int] = field(default_factory=list)  # the pooled tasks' trials that train too (data.pool)


def trial_split(seqs: Sequences, by: str, fold: str, val_frac: float, seed: int, n: int | None = None) -> TrialSplit:
    """LOUO (by="user": test every trial of user `fold`; by a file-name field: every trial with that value) or
    LOSO (by="trial": test every user's trial number `fold`, JIGSAWS' super trial out: the surgeons are seen in
    training, the test trials are not). Validation
    trials are whole trials of the training users, drawn by `seed`. by="all": every trial trains (a final model,
    no test trial). Only the first `n` trials (default: all) are split, the target task's; the rest (the pooled
    tasks', data.pool) train, less the test user's under LOUO: a surgeon never seen, in any task."""
    n_all = len(seqs.names)
    n = n_all if n is None else n
    t = _split_target(seqs, by, fold, val_frac, seed, n)
    left_out = (seqs.users if by == "user" else [f.get(by) for f in seqs.fields or [{}] * n_all])
    t.pool = [i for i in range(n, n_all) if by in ("trial", "all") or left_out[i] != str(fold)]
    return t


def _split_target(seqs: Sequences, by: str, fold: str, val_frac: float, seed: int, n: int) -> TrialSplit:
    if by == "all":  # a model for use: every labelled trial trains (less the validation trials), none is tested
        n_val = min(n - 1, int(round(val_frac * n))) if val_frac > 0 else 0
        perm = np.random.default_rng(seed).permutation(n)
        val, train = sorted(perm[:n_val].tolist()), sorted(perm[n_val:].tolist())
        return TrialSplit(train, val, [], f"every labelled trial: {len(train)} train / {len(val)} val trials, "
                                          "no test user")
    groups = [str(g) for g in (seqs.numbers[:n] if by == "trial" else seqs.groups(by, n))]
    present = sorted(set(groups), key=lambda g: (len(g), g))  # numerically for trial numbers
    kind = "trial number" if by == "trial" else by
    if str(fold) not in present:
        raise DataError(f"cv.fold={fold!r} is not a {kind} of this data; {kind}s present: {present}")
    fold = str(fold)
    test = [i for i, g in enumerate(groups) if g == fold]
    rest = [i for i, g in enumerate(groups) if g != fold]
    # validation trials come from the training trials only, whole trials, so validation is not optimistic
    n_val = min(len(rest) - 1, int(round(val_frac * len(rest)))) if val_frac > 0 else 0
    perm = np.random.default_rng(seed).permutation(rest)
    val, train = sorted(perm[:n_val].tolist()), sorted(perm[n_val:].tolist())
    what = f"LOSO: test trial {fold} of every user" if by == "trial" else f"LOUO: test user {fold}" if by == "user" \
        else f"leave one {by} out: test {by} {fold}"
    return TrialSplit(train, val, test, f"{what} ({len(test)} trials), {len(train)} train / {len(val)} val trials")


def listed_split(seqs: Sequences, test: list[int], val: list[int] | None, val_frac: float, seed: int, n: int,
                 what: str) -> TrialSplit:
    """A fold given by its test trials (and, where listed, its validation trials), of the first `n` (the target
    task's): the test users' other trials neither train nor validate (a user is on one side); validation trials
    are drawn from the rest as in LOUO where none are listed; the pooled tasks' trials of other users train."""
    test_users = {seqs.users[i] for i in test}
    rest = [i for i in range(n) if seqs.users[i] not in test_users]
    if val is None:
        n_val = min(len(rest) - 1, int(round(val_frac * len(rest)))) if val_frac > 0 else 0
        val = sorted(np.random.default_rng(seed).permutation(rest)[:n_val].tolist())
    elif bad := sorted({seqs.users[i] for i in val} & test_users):
        raise DataError(f"{what}: its validation list names test users {bad}")
    train = [i for i in rest if i not in set(val)]
    if not train:
        raise DataError(f"{what}: no training trial is left")
    t = TrialSplit(train, sorted(val), sorted(test), f"{what}: test {', '.join(seqs.names[i] for i in sorted(test))}; "
                                                     f"{len(train)} train / {len(val)} val trials")
    t.pool = [i for i in range(n, len(seqs.names)) if seqs.users[i] not in test_users]
    return t


def leave_out_split(seqs: Sequences, spec: WindowSpec, by: str, fold: str, val_frac: float, seed: int) -> Split:
    """The windows of `trial_split`'s trials."""
    t = trial_split(seqs, by, fold, val_frac, seed)
    return Split(*(seqs.starts(spec.span, part) for part in (t.train, t.val, t.test)), t.description)


def louo_split(seqs: Sequences, spec: WindowSpec, fold: str, val_frac: float, seed: int) -> Split:
    return leave_out_split(seqs, spec, "user", fold, val_frac, seed)


def holdout_split(seqs: Sequences, spec: WindowSpec, train_frac: float, val_frac: float, seed: int) -> Split:
    """The paper's grid-search split: shuffled windows of all trials, 70/30. Overlapping stride-1 windows put
    near-identical samples on both sides, so its accuracy is optimistic: LOUO is the figure that counts."""
    starts = np.random.default_rng(seed).permutation(seqs.starts(spec.span))
    n_train = int(round(train_frac * len(starts)))
    n_val = int(round(val_frac * n_train))
    return Split(np.sort(starts[n_val:n_train]), np.sort(starts[:n_val]), np.sort(starts[n_train:]),
                 f"shuffled holdout {train_frac:.0%}/{1 - train_frac:.0%} of windows (optimistic: windows overlap)")


@dataclass
class Normalizer:
    """Per-feature z-score; fitted on the frames of the training windows only."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray) -> Normalizer:
        if len(x) == 0:
            raise DataError("no training frames to fit the normalisation on")
        std = x.std(axis=0, dtype=np.float64)
        return cls(x.mean(axis=0, dtype=np.float64).astype(np.float32),
                   np.where(std > 1e-8, std, 1.0).astype(np.float32))  # constant columns stay constant

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return ((x - self.mean) / self.std).astype(np.float32)


class WindowDataset(torch.utils.data.Dataset):
    """Windows gathered in one vectorised step per batch (`__getitems__`), as a dict of tensors:
    k [B,obs,38], g_prev [B], g_obs [B,obs], g_fut [B,pred], p_obs [B,obs,6], p_fut [B,pred,6] (normalised),
    trial [B] and t [B] (index of the first observed sample within its trial)."""

    def __init__(self, feats: torch.Tensor, pos: torch.Tensor, labels: torch.Tensor, seqs: Sequences,
                 starts: np.ndarray, spec: WindowSpec):
        self.feats, self.pos, self.labels, self.spec = feats, pos, labels, spec
        self.starts = torch.from_numpy(starts.astype(np.int64))
        trial = seqs.trial_of(starts)
        self.trial = torch.from_numpy(trial)
        self.t = torch.from_numpy(starts - seqs.offsets[trial] + spec.past)

    def __len__(self) -> int:
        return len(self.starts)

    def __getitem__(self, i):
        return self.__getitems__([i])

    def __getitems__(self, indices) -> dict[str, torch.Tensor]:
        s = self.spec
        ix = torch.as_tensor(indices, dtype=torch.long)
        obs = self.starts[ix, None] + s.past + torch.arange(s.obs)
        fut = self.starts[ix, None] + s.past + s.obs + torch.arange(s.pred)
        batch = {"k": self.feats[obs], "g_obs": self.labels[obs], "p_obs": self.pos[obs],
                 "g_fut": self.labels[fut], "p_fut": self.pos[fut],
                 "trial": self.trial[ix], "t": self.t[ix]}
        batch["g_prev"] = self.labels[self.starts[ix] + s.past - 1] if s.past else torch.zeros_like(ix)
        return batch


class EpochSampler(torch.utils.data.Sampler):
    """Shuffles by (seed, epoch) alone, so a run resumed from a checkpoint sees the same order."""

    def __init__(self, n: int, seed: int, shuffle: bool = True, on_epoch=None):
        self.n, self.seed, self.shuffle, self.epoch, self.on_epoch = n, seed, shuffle, 0, on_epoch

    def set_epoch(self, epoch: int) -> None:  # Lightning calls it at every epoch start
        self.epoch = epoch
        if self.on_epoch is not None:
            self.on_epoch(epoch)

    def __len__(self) -> int:
        return self.n

    def __iter__(self):
        if not self.shuffle:
            return iter(range(self.n))
        g = torch.Generator().manual_seed(self.seed * 100_003 + self.epoch)
        return iter(torch.randperm(self.n, generator=g).tolist())
