"""A synthetic JIGSAWS: a folder in exactly the release's layout, deterministic by seed, written in seconds.

Gestures follow a Suturing-like grammar over the paper's Table I vocabulary (G1..G11 of Suturing, with
unannotated G0 gaps): four stitches, so a trial lasts one to three minutes and its phase matters (what follows
a stitch's G6 depends on how many came before). Each gesture moves each tooltip towards a gesture-specific place
in the workspace with a minimum-jerk profile, turns it about a gesture-specific axis and sets the gripper; users
differ in speed, amplitude, workspace offset, noise and their own version of every gesture's target, so
leave-one-user-out is a real generalisation test. Kinematics are physically consistent: positions in metres,
linear velocities are the time derivative of positions, rotation matrices are orthonormal and integrate the
angular velocities.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from surgformer.data.schema import N_COLS

VERSION = "v3"
HZ = 30
USERS = "BCDEFGHI"
SKILL = dict(zip(USERS, "EIINNNEN"))
THROWS = 4  # stitches per trial, as in JIGSAWS Suturing
# mean seconds of each gesture at speed 1 (the paper's Table I ids used by Suturing: 1-6, 8-11)
MEAN_SECONDS = {1: 3.0, 2: 4.5, 3: 6.0, 4: 4.5, 5: 3.0, 6: 6.0, 8: 2.5, 9: 2.5, 10: 2.0, 11: 5.0}


def _gesture_params(rng: np.random.Generator) -> dict:
    """Population-level signature of each gesture: target offsets (m), rotation axes/rates, gripper."""
    gestures = sorted(MEAN_SECONDS)
    return {g: dict(target=rng.normal(0, 0.035, (2, 3)), omega=rng.normal(0, 0.8, (2, 3)),
                    grip=rng.uniform(-0.3, 1.0, 2), wiggle=rng.uniform(0.5, 3.0)) for g in gestures}


def _user_style(rng: np.random.Generator, gestures: dict) -> dict:
    return dict(speed=rng.uniform(0.75, 1.35), amp=rng.uniform(0.75, 1.25), noise=rng.uniform(0.6, 1.6),
                offset=rng.normal(0, 0.01, (2, 3)),
                # each surgeon's own version of each gesture: the part LOUO cannot see in training
                own={g: dict(target=rng.normal(0, 0.02, (2, 3)), omega=rng.normal(0, 0.5, (2, 3)))
                     for g in gestures})


def _gesture_sequence(rng: np.random.Generator, style: dict, max_frames: int) -> list[tuple[int, int]]:
    """(gesture, frames) pairs, gesture 0 = unannotated gap. The task's phase matters: the trial opens with G1
    (reach for the needle) and G5, then THROWS stitches of [G8] G2 G3 G6 [G9|G10]; each stitch but the last
    ends by transferring the needle (G4), the last by dropping the suture (G11), so what follows G6 depends on
    how many stitches came before, and the first stitch's push (G3) is slower."""
    seq: list[tuple[int, int]] = []

    def add(g: int, scale: float = 1.0) -> bool:
        n = int(HZ * MEAN_SECONDS[g] * scale / style["speed"] * rng.lognormal(0, 0.15)) + 5
        seq.append((g, n))
        if g != 11 and rng.random() < 0.1:
            seq.append((0, int(rng.integers(4, 16))))
        return sum(k for _, k in seq) > max_frames

    def steps():
        yield 1, 1.0
        yield 5, 1.0
        for k in range(THROWS):
            if k and rng.random() < 0.3:
                yield 8, 1.0  # orient the needle before positioning it
            yield 2, 1.0
            if rng.random() < 0.15:  # a second try at positioning
                yield 8, 1.0
                yield 2, 0.7
            yield 3, 1.4 if k == 0 else 1.0
            yield 6, 1.0
            if rng.random() < 0.3:
                yield (9 if rng.random() < 0.5 else 10), 1.0
            yield (4 if k < THROWS - 1 else 11), 1.0

    for g, scale in steps():
        if add(g, scale) and g != 11:  # cut short: every trial still ends by dropping the suture (G11)
            add(11)
            break
    return seq


def _rodrigues(w: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(w)
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def _rodrigues_many(w: np.ndarray) -> np.ndarray:
    """_rodrigues of every row of w [n,3] at once -> [n,3,3]."""
    theta = np.linalg.norm(w, axis=1)
    k = w / np.where(theta > 1e-12, theta, 1.0)[:, None]
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(theta)[:, None, None], (1 - np.cos(theta))[:, None, None]
    return np.eye(3) + s * K + c * K @ K


def _trial(rng: np.random.Generator, params: dict, style: dict, max_frames: int):
    seq = _gesture_sequence(rng, style, max_frames)
    n = sum(k for _, k in seq)
    labels = np.concatenate([np.full(k, g) for g, k in seq])
    home = np.array([[-0.05, 0.0, 0.40], [0.05, 0.0, 0.40]]) + style["offset"]
    pos = np.empty((n, 2, 3))
    omega = np.empty((n, 2, 3))
    grip = np.empty((n, 2))
    home = home + rng.normal(0, 0.01, (2, 3))  # where this trial's wound sits
    cur, t0, prev_g = home.copy(), 0, 1
    cur_grip = np.zeros(2)
    upcoming = [next((h for h, _ in seq[i + 1:] if h), 11) for i in range(len(seq))]
    for (g, k), g_next in zip(seq, upcoming):
        p = params[g if g else prev_g]
        own = style["own"][g if g else prev_g]
        # each execution lands somewhere else around the gesture's usual place
        target = home + style["amp"] * (p["target"] + own["target"]) + rng.normal(0, 0.015, (2, 3))
        if g == 0:  # a pause: hold still, small drift
            target = cur
        s = np.linspace(0, 1, k + 1)[1:]
        mj = 10 * s**3 - 15 * s**4 + 6 * s**5  # minimum-jerk profile
        wig = 0.004 * style["amp"] * np.sin(2 * np.pi * p["wiggle"] * np.arange(k) / HZ)[:, None, None]
        pos[t0:t0 + k] = cur + mj[:, None, None] * (target - cur) + wig * (g != 0)
        rate = (p["omega"] + own["omega"]) * rng.uniform(0.5, 1.5)
        omega[t0:t0 + k] = rate * np.sin(np.pi * s)[:, None, None] * (g != 0)
        grip[t0:t0 + k] = cur_grip + (1 - np.exp(-6 * s))[:, None] * (p["grip"] - cur_grip) * (g != 0)
        # surgeons prepare the next action: over the last ~0.6 s the gripper and wrist turn start towards it
        ramp = np.clip((s - 1) * k / 18 + 1, 0, 1)[:, None]
        nxt = params[g_next]
        grip[t0:t0 + k] += 0.7 * ramp * (nxt["grip"] - grip[t0:t0 + k])
        omega[t0:t0 + k] += 0.6 * ramp[:, :, None] * nxt["omega"]
        cur, cur_grip, t0 = pos[t0 + k - 1].copy(), grip[t0 + k - 1].copy(), t0 + k
        prev_g = g if g else prev_g
    # smooth sensor-like noise (a random walk, then low-passed) so nothing is exactly piecewise
    walk = np.cumsum(rng.normal(0, 2e-4 * style["noise"], (n, 2, 3)), axis=0)
    pos += walk - np.linspace(0, 1, n)[:, None, None] * walk[-1]
    omega += rng.normal(0, 0.05 * style["noise"], omega.shape)
    grip += rng.normal(0, 0.02 * style["noise"], grip.shape)
    return labels, _mtm_psm_columns(rng, pos, omega, grip)


def _mtm_psm_columns(rng, pos, omega, grip) -> np.ndarray:
    n = len(pos)
    out = np.empty((n, N_COLS))
    # PSM: the MTM motion scaled down and seen from the camera frame (a fixed rotation and offset).
    A = _rodrigues(np.array([0.3, -0.2, 0.5]))
    for group, (scale, shift, rot) in enumerate([(1.0, np.zeros(3), np.eye(3)),
                                                 (0.2, np.array([0.02, -0.03, 0.08]), A)]):
        for arm in range(2):
            p = (pos[:, arm] - pos[0, arm]) * scale @ rot.T + pos[0, arm] * scale + shift
            R = np.empty((n, 3, 3))
            R[0] = rot @ _rodrigues(rng.normal(0, 0.5, 3))
            step = _rodrigues_many(omega[:, arm] / HZ)  # body-frame angular velocity integrated over one frame
            for t in range(1, n):
                R[t] = R[t - 1] @ step[t]
            c = 38 * group + 19 * arm
            out[:, c:c + 3] = p
            out[:, c + 3:c + 12] = R.reshape(n, 9)
            out[:, c + 12:c + 15] = np.gradient(p, 1 / HZ, axis=0)
            out[:, c + 15:c + 18] = omega[:, arm]
            out[:, c + 18] = grip[:, arm] * (0.8 if group else 1.0)
    return out


def write_synthetic(root: str | os.PathLike, seed: int = 0, task: str = "Suturing", users: str = USERS,
                    trials_per_user: int = 5, max_seconds: float = 180.0) -> Path:
    """Write a synthetic task under `root` in the JIGSAWS layout and return `root`."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    params = _gesture_params(rng)
    tdir = root / task
    kin_dir, tr_dir = tdir / "kinematics" / "AllGestures", tdir / "transcriptions"
    kin_dir.mkdir(parents=True, exist_ok=True)
    tr_dir.mkdir(parents=True, exist_ok=True)
    meta, names = [], {}
    for u in users:
        style = _user_style(rng, params)
        for k in range(1, trials_per_user + 1):
            name = f"{task}_{u}{k:03d}"
            labels, kin = _trial(rng, params, style, int(max_seconds * HZ))
            np.savetxt(kin_dir / f"{name}.txt", kin, fmt="%14.8f", delimiter=" ")
            starts = np.flatnonzero(np.diff(np.r_[-1, labels]) != 0)
            ends = np.r_[starts[1:], len(labels)]
            with open(tr_dir / f"{name}.txt", "w") as f:
                for s, e in zip(starts, ends):
                    if labels[s]:
                        f.write(f"{s + 1} {e} G{labels[s]} \n")
            grs = int(rng.integers(18, 30) if SKILL.get(u) == "E" else rng.integers(8, 22))
            items = "\t".join(str(rng.integers(1, 6)) for _ in range(6))
            meta.append(f"{name}\t\t{SKILL.get(u, 'I')}\t{grs}\t\t{items}")
            names.setdefault(u, []).append(name)
    (tdir / f"meta_file_{task}.txt").write_text("\n".join(meta) + "\n")
    split = root / "Experimental_setup" / task / "unBalanced" / "GestureRecognition" / "UserOut"
    for i, u in enumerate(users, start=1):
        d = split / f"{i}_Out" / "itr_1"
        d.mkdir(parents=True, exist_ok=True)
        for fname, test in (("Test.txt", True), ("Train.txt", False)):
            rows = [f"{n}.txt           {n}.txt" for v in users if (v == u) == test for n in names[v]]
            (d / fname).write_text("\n".join(rows) + "\n")
    return root


def ensure_synthetic(cache_root: str | os.PathLike, seed: int = 0, task: str = "Suturing", **kw) -> Path:
    """The synthetic dataset for these settings, generated once into the cache (atomically) and reused."""
    tag = "-".join(f"{k}{v}" for k, v in sorted(kw.items()))
    root = Path(cache_root).expanduser() / "synthetic" / f"{VERSION}-seed{seed}-{task}{'-' + tag if tag else ''}"
    if (root / ".complete").exists():
        return root
    tmp = root.with_name(root.name + f".tmp{os.getpid()}")
    write_synthetic(tmp, seed=seed, task=task, **kw)
    (tmp / ".complete").touch()
    try:
        os.replace(tmp, root)
    except OSError:  # another process finished first
        import shutil
        shutil.rmtree(tmp, ignore_errors=True)
    return root
