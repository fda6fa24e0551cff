"""Writing a trial as a recording in the table layout (`python -m surgformer.data --write-table`): the format
example of data=table and the fixture its tests read."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from surgformer.data.channels import DA_VINCI
from surgformer.data.rotations import matrix_to_quat
from surgformer.data.schema import Trial
from surgformer.data.synthetic import _rodrigues_many
from surgformer.data.table import HZ
from surgformer.data.table_map import default_columns  # noqa: F401 (the files' map)


def write_table(trial: Trial, out: Path, hz: float = 100.0, jitter: float = 0.0, drop: float = 0.0,
                seed: int = 0, quaternions: bool = True, start: float = 0.0) -> Path:
    """A JIGSAWS trial as a recording in the table layout (the default column map's names): sampled at `hz`
    from the 30 Hz frames (positions linearly, rotations as quaternions along the shorter arc), timestamps in
    seconds with uniform `jitter` (a fraction of the sample period) and a fraction `drop` of samples left out
    (never the first or last), plus its label table. The test fixture for data=table, and a format example."""
    rng = np.random.default_rng(seed)
    kin = trial.kinematics.astype(np.float64)
    n = len(kin)
    t30 = np.arange(n) / HZ
    t = np.arange(int(math.floor(t30[-1] * hz + 1e-9)) + 1) / hz
    if t[-1] < t30[-1]:
        t = np.r_[t, t30[-1]]
    t[1:-1] += rng.uniform(-jitter, jitter, len(t) - 2) / hz
    keep = np.r_[True, rng.random(len(t) - 2) >= drop, True]
    t = t[keep]
    head, cols = ["time"], [t + start]
    for k, m in enumerate(DA_VINCI):
        b = 19 * k
        fields = [("pos", [f"{m}_{a}" for a in "xyz"], kin[:, b:b + 3])]
        r = kin[:, b + 3:b + 12].reshape(n, 3, 3)
        if quaternions:
            q = matrix_to_quat(r)
            q *= np.cumprod(np.r_[1.0, np.sign(np.einsum("ij,ij->i", q[1:], q[:-1]) + 1e-12)])[:, None]
            fields.append(("quat", [f"{m}_q{a}" for a in "xyzw"], q))
        else:
            fields.append(("rot", [f"{m}_r{i}{j}" for i in range(1, 4) for j in range(1, 4)], r.reshape(n, 9)))
        fields += [("vel", [f"{m}_v{a}" for a in "xyz"], kin[:, b + 12:b + 15]),
                   ("angvel", [f"{m}_w{a}" for a in "xyz"], kin[:, b + 15:b + 18]),
                   ("grip", [f"{m}_grip"], kin[:, b + 18:b + 19])]
        for f, names, v in fields:
            vals = np.stack([np.interp(t, t30, v[:, j]) for j in range(v.shape[1])], 1)
            if f == "quat":
                vals /= np.linalg.norm(vals, axis=1, keepdims=True)
            head += names
            cols += list(vals.T)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{trial.name}.csv"
    body = np.stack(cols, 1)
    with open(path, "w") as f:
        f.write(",".join(head) + "\n")
        np.savetxt(f, body, fmt="%.9g", delimiter=",")
    if trial.labels is not None:
        rows = ["start,end,gesture"]
        idx = np.flatnonzero(np.diff(np.r_[-1, trial.labels]) != 0)
        for s, e in zip(idx, np.r_[idx[1:], n]):
            if trial.labels[s]:
                rows.append(f"{start + s / HZ:.6f},{start + e / HZ:.6f},G{trial.labels[s]}")
        (out / f"{trial.name}.labels.csv").write_text("\n".join(rows) + "\n")
    return path


# ---------------------------------------------------------------- the six-sensor twin (docs/data.md's example)

SENSORS = ("left_wrist", "left_thumb", "left_index", "right_wrist", "right_thumb", "right_index")
# the twin's gesture names, in class order (class k + 1): the synthetic Suturing's G1..G6, G8..G11
ACTIONS = ("reach", "position", "push", "transfer", "center", "pull", "orient", "tighten", "loosen", "drop")
GESTURE_IDS = (1, 2, 3, 4, 5, 6, 8, 9, 10, 11)


def matrix_to_euler_xyz(r: np.ndarray) -> np.ndarray:
    """Rotations [n, 3, 3] -> Euler angles [n, 3] in degrees, extrinsic xyz (R = Rz Ry Rx), each in (-180, 180]."""
    a = np.arctan2(r[:, 2, 1], r[:, 2, 2])
    b = -np.arcsin(np.clip(r[:, 2, 0], -1.0, 1.0))
    c = np.arctan2(r[:, 1, 0], r[:, 0, 0])
    return np.degrees(np.stack([a, b, c], 1))


def participant(users: str, user: str) -> str:
    """The twin's name of a synthetic user: P001 for the first of `users`."""
    return f"P{users.index(user) + 1:03d}"


def sensor_name(trial: Trial, users: str) -> str:
    """P001_balloon1-like names: the participant, the condition, the trial."""
    return f"{participant(users, trial.user)}_{('balloon', 'tissue')[trial.number % 2]}{trial.number}"


def write_sensors(trial: Trial, out: Path, users: str, seed: int = 0) -> Path:
    """A synthetic trial as an open-surgery recording of six electromagnetic sensors, three a hand, at 30 Hz
    with no time column: position (m) and Euler angles (extrinsic xyz, degrees, wrapped at ±180) a sensor, one
    scalar channel (`wrist_gap`, m), and a label table of 0-based frame numbers, end inclusive, every frame
    labelled (`idle`: no gesture). The index and thumb sensors follow the instrument (the tooltip, and the thumb
    opening with the gripper); the wrists only drift slowly with the hand (a 5 s average of it plus a random
    walk), so a model that reads the wrists alone knows far less than one that reads every sensor."""
    rng = np.random.default_rng(seed)
    kin = trial.kinematics.astype(np.float64)
    n = len(kin)
    head, cols, wrists = [], [], []
    for side, psm, mtm in (("left", 38, 0), ("right", 57, 19)):
        rot = kin[:, psm + 3:psm + 12].reshape(n, 3, 3)
        grip = kin[:, psm + 18]
        tip = kin[:, psm:psm + 3]
        thumb = tip + rot @ np.array([0.0, 0.004, 0.0]) + (rot @ np.array([0.0, 0.01, 0.0])) * grip[:, None]
        k = np.ones(150) / 150  # 5 s at 30 Hz
        hand = np.stack([np.convolve(np.pad(kin[:, mtm + i], 75, mode="edge"), k, "same")[75:75 + n]
                         for i in range(3)], 1) * 0.15
        wrist = hand + np.cumsum(rng.normal(0, 1e-3, (n, 3)), 0) + np.array([0.0, -0.08, 0.0])
        wander = np.cumsum(rng.normal(0, 0.01, (n, 3)), 0)
        wrist_rot = _rodrigues_many(wander)
        wrists.append(wrist)
        for name, p, r in (("wrist", wrist, wrist_rot), ("thumb", thumb, rot), ("index", tip, rot)):
            body = f"{side}_{name}"
            head += [f"{body}_{a}" for a in "xyz"] + [f"{body}_r{a}" for a in "xyz"]
            cols += list(p.T) + list(matrix_to_euler_xyz(r).T)
    head.append("wrist_gap")
    cols.append(np.linalg.norm(wrists[0] - wrists[1], axis=1))
    out.mkdir(parents=True, exist_ok=True)
    name = sensor_name(trial, users)
    path = out / f"{name}.csv"
    with open(path, "w") as f:
        f.write(",".join(head) + "\n")
        np.savetxt(f, np.stack(cols, 1), fmt="%.7g", delimiter=",")
    if trial.labels is not None:
        names = {0: "idle", **{g: a for g, a in zip(GESTURE_IDS, ACTIONS)}}
        idx = np.flatnonzero(np.diff(np.r_[-1, trial.labels]) != 0)
        rows = [f"{s} {e - 1} {names[int(trial.labels[s])]}" for s, e in zip(idx, np.r_[idx[1:], n])]
        (out / f"{name}.labels.txt").write_text("\n".join(rows) + "\n")
    return path


def write_sensor_folds(out: Path, users: str, k: int = 4) -> None:
    """The dataset's own folds by participant: <out>/folds/<f>/test.txt, one participant a line."""
    for f in range(k):
        d = out / "folds" / str(f + 1)
        d.mkdir(parents=True, exist_ok=True)
        (d / "test.txt").write_text("".join(participant(users, u) + "\n" for u in users[f::k]))

