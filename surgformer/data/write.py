"""Writing a trial as a recording in the table layout (`python -m surgformer.data --write-table`): the format
example of data=table and the fixture its tests read."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from surgformer.data.channels import DA_VINCI
from surgformer.data.rotations import matrix_to_quat
from surgformer.data.schema import Trial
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
