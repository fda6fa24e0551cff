"""What a gesture forecast is for: what comes next and when. Per test window (the last observed sample t and the
T_pred future samples), at the model's rate:

- change windows: the windows in which the true gesture changes inside the horizon (the rest only measure
  persistence); accuracy over their steps;
- the next gesture: the first gesture after t that differs from the current one (wherever it starts), against
  the model's most likely next gesture and the grammar's most frequent successor;
- time to change: samples until the current gesture ends (capped), against the median remaining duration a
  model's survival curve gives and the training users' mean remaining duration given the gesture and the time
  already spent in it (a survival baseline);
- the calibration of the predicted chance of a change within the horizon (reliability bins, ECE).

Every function reads labels up to t only for what is predicted, and the truth after t only for scoring.
"""

from __future__ import annotations

import numpy as np

NONE = -1


def segments_of(labels: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per sample: how many samples its gesture has lasted before it (0 on a segment's first sample), how many
    samples until a different gesture starts (to the trial's end for its last segment), and that next gesture
    (NONE for a trial's last segment)."""
    n = len(labels)
    elapsed, remaining, nxt = np.zeros(n, np.int64), np.zeros(n, np.int64), np.full(n, NONE, np.int64)
    for a, b in zip(offsets[:-1], offsets[1:]):
        seg = labels[a:b]
        if not len(seg):
            continue
        cuts = np.flatnonzero(np.diff(seg) != 0) + 1
        starts, ends = np.r_[0, cuts], np.r_[cuts, len(seg)]
        for k, (s, e) in enumerate(zip(starts, ends)):
            elapsed[a + s:a + e] = np.arange(e - s)
            remaining[a + s:a + e] = np.arange(e - s, 0, -1)
            if k + 1 < len(starts):
                nxt[a + s:a + e] = seg[ends[k]]
    return elapsed, remaining, nxt


def change_mask(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """[N, P] future labels, [N] current label -> [N] whether the gesture changes inside the horizon."""
    return (target != current[:, None]).any(1)


def change_accuracy(pred: np.ndarray, target: np.ndarray, current: np.ndarray) -> tuple[float, int]:
    """Per-step accuracy over the change windows, and how many there are (nan, 0 when none)."""
    m = change_mask(target, current)
    return (float((pred[m] == target[m]).mean()) if m.any() else float("nan")), int(m.sum())


def next_from_probs(probs: np.ndarray, current: np.ndarray) -> np.ndarray:
    """[N, P, C] forecast distributions -> [N] the most likely gesture other than the current one, summed over
    the horizon's steps (for the duration head the same as its next-gesture distribution)."""
    mass = probs.sum(1).copy()
    mass[np.arange(len(current)), current] = -np.inf
    return mass.argmax(1)


def median_remaining(survive: np.ndarray) -> np.ndarray:
    """[N, P] S_j = P(the current gesture has not ended by step j), j = 1..P -> [N] the median number of samples
    until it ends (the point forecast that minimises the absolute error): the first j with S_j <= 1/2, past the
    horizon continued at the last step's hazard."""
    s = np.clip(survive, 1e-12, 1.0)
    prev = np.c_[np.ones(len(s)), s[:, :-1]]
    h = np.clip(1 - s[:, -1] / prev[:, -1], 1e-6, 1 - 1e-12)  # the last step's hazard
    within = s <= 0.5
    beyond = s.shape[1] + np.ceil(np.log(0.5 / s[:, -1]) / np.log1p(-h) - 1e-9)
    return np.where(within.any(1), within.argmax(1) + 1, beyond)


def survival_baseline(durations: dict[int, np.ndarray], current: np.ndarray, elapsed: np.ndarray, cap: int,
                      horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """From the training segments' durations per gesture (samples): for each window, the mean remaining
    duration min(D - e, cap) over the segments of its gesture that lasted longer than the e samples already
    spent (e + 1 counting t), and the fraction of those that end within the horizon (its chance of a change).
    A gesture or elapsed time the training users never reached: ends at the next sample, change certain."""
    rem, p = np.ones(len(current)), np.ones(len(current))
    for g in np.unique(current):
        d = np.sort(durations.get(int(g), np.zeros(0)))
        for e in np.unique(elapsed[current == g]):
            longer = d[d > e] - e  # a segment of D samples, e of them before t: D - e until the next gesture
            if len(longer):
                at = (current == g) & (elapsed == e)
                rem[at] = np.minimum(longer, cap).mean()
                p[at] = (longer <= horizon).mean()
    return rem, p


def ece(prob: np.ndarray, outcome: np.ndarray, bins: int = 10) -> tuple[float, list[tuple[float, float, int]]]:
    """Expected calibration error of predicted chances against 0/1 outcomes over equal-width bins, and the
    reliability diagram's points (mean predicted, observed frequency, count) of the bins that hold any."""
    prob, outcome = np.asarray(prob, float), np.asarray(outcome, float)
    idx = np.minimum((prob * bins).astype(int), bins - 1)
    points, err = [], 0.0
    for b in range(bins):
        m = idx == b
        if m.any():
            points.append((float(prob[m].mean()), float(outcome[m].mean()), int(m.sum())))
            err += m.mean() * abs(prob[m].mean() - outcome[m].mean())
    return float(err), points
