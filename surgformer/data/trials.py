"""Whole trials for long-context models: padded, masked batches of whole trials (or long random crops in
training), with augmentation that imitates another surgeon (off at validation and test).

A batch is a dict of tensors: k [B,T,F] normalised kinematics, p [B,T,6] normalised tooltip positions,
g [B,T] labels, mask [B,T] (True on real frames), trial [B], start [B] (first frame of a crop, at the model's
rate) and length [B]; validation and test batches add g30, each trial's labels at 30 Hz (a list).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from surgformer.data.schema import DataError


@dataclass
class Augment:
    """Random per-trial changes of style, each off at 0: rotation of the workspace about the camera's z axis
    (uniform in ±rotate_deg; positions, velocities, angular velocities and rotation matrices turn together),
    scaling of positions (about the trial's mean) and linear velocities by U(1-scale, 1+scale), and time
    warping: the trial replayed U(1-time_warp, 1+time_warp) times as fast (labels follow their frames,
    velocities scale with the speed)."""

    rotate_deg: float = 0.0
    scale: float = 0.0
    time_warp: float = 0.0

    def __post_init__(self):
        for name in ("rotate_deg", "scale", "time_warp"):
            v = getattr(self, name)
            if v < 0 or (name != "rotate_deg" and v >= 1):
                raise DataError(f"data.augment.{name} must be >= 0{' and < 1' if name != 'rotate_deg' else ''}, "
                                f"got {v}")

    @property
    def active(self) -> bool:
        return bool(self.rotate_deg or self.scale or self.time_warp)


class Columns:
    """Where each field of each body sits in a feature row (from `Inputs.kinds`)."""

    def __init__(self, kinds: list[tuple[int, str, int]]):
        by: dict[tuple[int, str], list[int]] = {}
        for i, (col, field, _) in enumerate(kinds):
            by.setdefault((col // 19, field), []).append(i)
        self.groups = {f: [np.array(v) for (m, ff), v in sorted(by.items()) if ff == f]
                       for f in ("pos", "rot", "vel", "angvel")}
        self.pos = np.array(sorted(i for (col, f, _), i in zip(kinds, range(len(kinds))) if f == "pos"))


def augment(aug: Augment, cols: Columns, feats: np.ndarray, pos: np.ndarray, labels: np.ndarray,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One trial (raw units: metres for kinematics, mm for pos) with a random change of style."""
    feats, pos = feats.astype(np.float64), pos.astype(np.float64)
    if aug.time_warp:
        speed = rng.uniform(1 - aug.time_warp, 1 + aug.time_warp)
        n = max(2, int(round(len(feats) / speed)))
        at = np.minimum(np.arange(n) * speed, len(feats) - 1)
        lo = np.floor(at).astype(int)
        hi, w = np.minimum(lo + 1, len(feats) - 1), (at - lo)[:, None]
        feats, pos = feats[lo] * (1 - w) + feats[hi] * w, pos[lo] * (1 - w) + pos[hi] * w
        labels = labels[np.rint(at).astype(int)]
        for f in ("vel", "angvel"):
            for idx in cols.groups[f]:
                feats[:, idx] *= speed
    if aug.scale:
        s = rng.uniform(1 - aug.scale, 1 + aug.scale)
        for idx in cols.groups["pos"]:
            feats[:, idx] = (feats[:, idx] - feats[:, idx].mean(0)) * s + feats[:, idx].mean(0)
        for idx in cols.groups["vel"]:
            feats[:, idx] *= s
        pos = (pos - pos.mean(0)) * s + pos.mean(0)
    if aug.rotate_deg:
        a = np.deg2rad(rng.uniform(-aug.rotate_deg, aug.rotate_deg))
        rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        for f in ("pos", "vel", "angvel"):
            for idx in cols.groups[f]:
                feats[:, idx] = feats[:, idx] @ rz.T
        for idx in cols.groups["rot"]:  # row-major 3x3: R' = Rz R
            feats[:, idx] = (rz @ feats[:, idx].reshape(-1, 3, 3)).reshape(-1, 9)
        pos = (pos.reshape(-1, 2, 3) @ rz.T).reshape(-1, 6)
    return feats.astype(np.float32), pos.astype(np.float32), labels


class TrialDataset(torch.utils.data.Dataset):
    """Trials `trials` of `seqs`, normalised with the training split's statistics; in training, random crops of
    `crop` samples (None: whole trials) and `aug`, drawn from (seed, epoch, trial) so a resumed run sees the same
    batches."""

    def __init__(self, seqs, trials: list[int], feat_norm, pos_norm, cols: Columns, aug: Augment | None = None,
                 crop: int | None = None, seed: int = 0, labels30: list[np.ndarray] | None = None):
        self.seqs, self.trials, self.feat_norm, self.pos_norm = seqs, list(trials), feat_norm, pos_norm
        self.cols, self.aug, self.crop, self.seed, self.epoch = cols, aug, crop, seed, 0
        self.labels30 = labels30  # each trial's labels at the release's 30 Hz (scoring), by trial index

    def __len__(self) -> int:
        return len(self.trials)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def item(self, i: int) -> dict:
        t = self.trials[i]
        rows = self.seqs.rows(t)
        feats, pos, labels = self.seqs.feats[rows], self.seqs.pos[rows], self.seqs.labels[rows]
        rng = np.random.default_rng([self.seed, self.epoch, t])
        if self.aug is not None and self.aug.active:
            feats, pos, labels = augment(self.aug, self.cols, feats, pos, labels, rng)
        start = 0
        if self.crop is not None and len(feats) > self.crop:
            start = int(rng.integers(0, len(feats) - self.crop + 1))
            feats, pos, labels = (x[start:start + self.crop] for x in (feats, pos, labels))
        item = {"k": self.feat_norm(feats), "p": self.pos_norm(pos), "g": labels, "trial": t, "start": start}
        if self.labels30 is not None:
            item["g30"] = self.labels30[t]
        return item

    def __getitem__(self, i):
        return self.item(i)

    def __getitems__(self, indices) -> dict[str, torch.Tensor]:
        return collate([self.item(i) for i in indices])


def collate(items: list[dict]) -> dict[str, torch.Tensor]:
    """Pad trials to the longest; `mask` marks real frames."""
    lengths = [len(it["g"]) for it in items]
    T = max(lengths)
    out = {"k": torch.zeros(len(items), T, items[0]["k"].shape[1]), "p": torch.zeros(len(items), T, 6),
           "g": torch.zeros(len(items), T, dtype=torch.long), "mask": torch.zeros(len(items), T, dtype=torch.bool)}
    for j, (it, n) in enumerate(zip(items, lengths)):
        out["k"][j, :n] = torch.from_numpy(it["k"])
        out["p"][j, :n] = torch.from_numpy(it["p"])
        out["g"][j, :n] = torch.from_numpy(np.asarray(it["g"]))
        out["mask"][j, :n] = True
    out["trial"] = torch.tensor([it["trial"] for it in items])
    out["start"] = torch.tensor([it["start"] for it in items])
    out["length"] = torch.tensor(lengths)
    if "g30" in items[0]:
        out["g30"] = [it["g30"] for it in items]  # ragged: kept as a list
    return out
