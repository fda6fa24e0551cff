"""What a gesture forecast is for: what comes next and when. Per test window (the last observed sample t and the
T_pred future samples), at the model's rate:

- change windows: the windows in which the true gesture changes inside the horizon (the rest only measure
  persistence); accuracy over their steps;
- the next gesture: the first gesture after t that differs from the current one (wherever it starts), against
  the model's most likely next gesture and the grammar's most frequent successor;
- time to change: samples until the current gesture ends (capped), against the median remaining duration a
  model's survival curve gives and the training users' mean remaining duration given the gesture and the time
  already spent in it (a survival baseline), its median (the same baseline at its least absolute error), and
  that median with the training durations stretched to the surgeon's pace so far in the trial (the pace
  baseline);
- the calibration of the predicted chance of a change within the horizon (reliability bins, ECE).

Every function reads labels up to t only for what is predicted, and the truth after t only for scoring.
"""

from __future__ import annotations

import numpy as np

from surgformer import segmental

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


def next_change(future, current: int | None, step_s: float) -> tuple[int | None, float | None]:
    """One forecast [T_pred] of gestures after a frame whose gesture is `current`: the first predicted gesture
    that differs and in how many seconds (None, None: no change within the horizon)."""
    k = next((j for j, g in enumerate(future) if g != current), None)
    return (None, None) if k is None else (int(future[k]), round((k + 1) * step_s, 3))


def change_mask(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """[N, P] future labels, [N] current label -> [N] whether the gesture changes inside the horizon."""
    return (target != current[:, None]).any(1)


def change_accuracy(pred: np.ndarray, target: np.ndarray, current: np.ndarray) -> tuple[float, int]:
    """Per-step accuracy over the change windows, and how many there are (nan, 0 when none)."""
    m = change_mask(target, current)
    return (float((pred[m] == target[m]).mean()) if m.any() else float("nan")), int(m.sum())


def next_from_probs(probs: np.ndarray, current: np.ndarray, log_prior: np.ndarray | float = 0.0) -> np.ndarray:
    """[N, P, C] forecast distributions -> [N] the most likely gesture other than the current one, summed over
    the horizon's steps (for the duration head the same as its next-gesture distribution), its log-chance plus
    `log_prior` [N, C] (a grammar's, weighted; 0: none)."""
    mass = np.log(np.maximum(probs.sum(1), 1e-30)) + log_prior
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
                      horizon: int, pace: np.ndarray | None = None, level: np.ndarray | float | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """From the training segments' durations per gesture (samples): for each window, the mean remaining
    duration min(D - e, cap) over the segments of its gesture that lasted longer than the e samples already
    spent (e + 1 counting t), or with `level` (per window, or one number) that quantile of it (0.5: the
    median, the point forecast of least absolute error), and the fraction of those segments that end within
    the horizon (its chance of a change). A gesture or elapsed time the training users never reached: ends at
    the next sample, change certain. `pace` [N] (see pace()): the durations stretched by r (D -> r D) first."""
    n = len(current)
    rem, p = np.ones(n), np.ones(n)
    pace = np.ones(n) if pace is None else np.asarray(pace, float)
    levels = np.broadcast_to(np.nan if level is None else level, n).astype(float)
    current, elapsed = np.asarray(current), np.asarray(elapsed, float)
    for g in np.unique(current):  # each gesture's windows at once, its durations in ascending order
        ours, D = np.flatnonzero(current == g), np.sort(durations.get(int(g), np.zeros(0)))
        if not len(D):
            continue
        for i in np.array_split(ours, 1 + len(ours) * len(D) // 2 ** 20):  # [windows, segments] in chunks
            e = elapsed[i, None]
            longer = pace[i, None] * D[None] - e  # ascending along each row; the segments still on: a suffix
            on = longer > 0
            k = on.sum(1)
            left = np.minimum(longer, cap)
            mean = np.where(on, left, 0.0).sum(1) / np.maximum(k, 1)
            within = (on & (longer <= horizon)).sum(1) / np.maximum(k, 1)
            h = (k - 1) * np.nan_to_num(levels[i])  # numpy's linear quantile of the suffix, interpolated as numpy's
            lo, rows = np.floor(h).astype(int), np.arange(len(i))
            a, b = (left[rows, np.minimum(len(D) - k + lo + j, len(D) - 1)] for j in (0, 1))
            t, some = h - lo, k > 0
            quantile = np.where(t >= 0.5, b - (b - a) * (1 - t), a + (b - a) * t)
            rem[i[some]], p[i[some]] = np.where(np.isnan(levels[i]), mean, quantile)[some], within[some]
    return rem, p


def hazards(durations: dict[int, np.ndarray], n_classes: int, size: int) -> np.ndarray:
    """[C, size]: per gesture, the chance h(x) that a segment ends with its x-th sample given that it lasted
    that far, from the training segments' durations D: (#{D = x} + h0) / (#{D >= x} + 1), pulled toward h0 = 1 /
    the mean duration where few segments lasted x (the geometric hazard; h(x) for x >= size: h(size - 1)). The
    survival baseline's curve: a segment that has lasted e samples goes on past step j with chance
    prod_{i <= j} (1 - h(e + i))."""
    every = np.concatenate([d for d in durations.values()]) if durations else np.ones(1)
    out = np.empty((n_classes, size))
    x = np.arange(size)
    for g in range(n_classes):
        d = np.round(durations.get(g, every)).astype(int)
        h0 = 1.0 / max(d.mean(), 1.0)
        ends, alive = np.bincount(d, minlength=size)[:size], (d[None] >= x[:, None]).sum(1)
        out[g] = (ends + h0) / (alive + 1.0)
    return np.clip(out, 1e-4, 1 - 1e-4)


def mean_durations(durations: dict[int, np.ndarray], n_classes: int) -> np.ndarray:
    """Each gesture's mean segment duration in samples (inf for a gesture never seen)."""
    return np.array([durations[g].mean() if g in durations else np.inf for g in range(n_classes)])


class Pace:
    """The surgeon's pace so far in a trial: (samples its finished segments lasted + prior) / (the training
    users' mean durations of those gestures + prior), over the finished segments whose gesture the training
    users performed (mean_duration finite; NONE skipped); 1 before any, or with an infinite prior. `prior`
    (samples) pulls the factor toward 1 while little has been seen. Offline (pace()) and streaming alike."""

    def __init__(self, mean_duration: np.ndarray, prior: float):
        self.mean, self.prior, self.lasted, self.expected = mean_duration, prior, 0.0, 0.0

    def ratio(self) -> float:
        p = self.prior
        return (self.lasted + p) / (self.expected + p) if np.isfinite(p) and self.expected + p > 0 else 1.0

    def finish(self, g: int, samples: int) -> None:
        """A segment of gesture g has ended after `samples` (g NONE: no label, a recogniser warming up)."""
        if g >= 0 and np.isfinite(self.mean[g]):
            self.lasted, self.expected = self.lasted + samples, self.expected + self.mean[g]


def pace(labels: np.ndarray, offsets: np.ndarray, mean_duration: np.ndarray, prior: float) -> np.ndarray:
    """Per sample, Pace over the segments of its trial before its own. Reads no later sample."""
    r = np.ones(len(labels))
    for a, b in zip(offsets[:-1], offsets[1:]):
        seg, so_far = labels[a:b], Pace(mean_duration, prior)
        cuts = np.flatnonzero(np.diff(seg) != 0) + 1
        for s, e in zip(np.r_[0, cuts], np.r_[cuts, len(seg)]):
            r[a + s:a + e] = so_far.ratio()
            so_far.finish(int(seg[s]), e - s)
    return r


def time_to_change(stay: np.ndarray, cur: np.ndarray, since: np.ndarray, pace: np.ndarray,
                   durations: dict[int, np.ndarray], cap: int) -> np.ndarray:
    """A duration head's samples until the current gesture ends [N], from S_j = P(it goes on to step j) [N, P]:
    the median within the horizon where the head expects the change there; elsewhere the median of the same
    distribution continued past the horizon by the training `durations` stretched by `pace` (pace): with
    S(P + x) = S_P S_tail(x), the horizon plus the tail's (1 - 1/(2 S_P)) quantile; capped."""
    P = stay.shape[1]
    level = 1 - 0.5 / np.maximum(stay[:, -1], 0.5)
    tail, _ = survival_baseline(durations, cur, since + P, cap, P, pace, level)
    inside = (stay <= 0.5).any(1)
    return np.minimum(np.where(inside, median_remaining(stay), P + tail), cap)


def transcriptions(labels: np.ndarray, offsets: np.ndarray, trials, n_classes: int
                   ) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """These trials' transcriptions -> how often each gesture followed each one [C, C], and every segment's
    duration in samples, by gesture."""
    follow, durations = np.zeros((n_classes, n_classes)), {}
    for i in trials:
        segs = segmental.segments(labels[offsets[i]: offsets[i + 1]])
        for (a, s, e), nxt in zip(segs, [*segs[1:], None]):
            durations.setdefault(int(a), []).append(e - s)
            if nxt is not None:
                follow[a, nxt[0]] += 1
    return follow, {g: np.array(d) for g, d in durations.items()}


def successors(follow: np.ndarray) -> np.ndarray:
    """[C, C] how often each gesture followed each one -> [C] the grammar's next gesture: the most frequent one
    after each (a gesture never seen, or never followed: itself)."""
    return np.where(follow.sum(1) > 0, follow.argmax(1), np.arange(len(follow)))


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


def switch_forecast(current: np.ndarray, k: np.ndarray, g: np.ndarray, horizon: int) -> np.ndarray:
    """[N] current gestures, samples until the predicted change k, gesture after it g (NONE: hold) -> [N, P]
    labels: the current gesture before step k, g from it."""
    g = np.where(g == NONE, current, g)
    return np.where(np.arange(1, horizon + 1) >= np.asarray(k)[:, None], g[:, None], current[:, None])


def duration_oracles(w: dict, train: dict[int, np.ndarray], own: dict[int, np.ndarray], follow: np.ndarray,
                     horizon: int, cap: int) -> dict[str, float]:
    """How far time to change and the change windows can get from gesture durations alone, even told what no
    forecast may know. `w`: test_windows' arrays (current, elapsed, remaining, next, target, pace); `train`,
    `own`: the training users' and the test surgeon's own segment durations by gesture (own holds the very
    segments scored); `follow` [C, C]: the training users' transitions (the grammar: successors). Time to change
    (mean absolute error, samples, capped) from the median remaining duration of: the training durations
    (survival_median), stretched by the pace so far (pace), by the surgeon's true pace over all their trials
    (true_pace), by their true pace in each gesture (true_gesture_pace), and their own durations
    (own_durations). Change-window accuracy: holding; the true next gesture at each of those medians
    (next_known+...); the grammar's next at the true time."""
    cur, e, true_rem = w["current"], w["elapsed"], np.minimum(w["remaining"], cap)
    tm, om = mean_durations(train, len(follow)), mean_durations(own, len(follow))
    seen = [g for g in own if np.isfinite(tm[g])]
    # the surgeon's true pace: their durations against the training users' means, gestures both did (1: none)
    pace = sum(own[g].sum() for g in seen) / sum(len(own[g]) * tm[g] for g in seen) if seen else 1.0
    with np.errstate(invalid="ignore", divide="ignore"):
        per_g = np.where(np.isfinite(om) & np.isfinite(tm), om / tm, pace)
    medians = {"survival_median": (train, None), "pace": (train, w["pace"]),
               "true_pace": (train, np.full(len(cur), pace)), "true_gesture_pace": (train, per_g[cur]),
               "own_durations": (own, None)}

    def acc(k, g):
        return change_accuracy(switch_forecast(cur, k, g, horizon), w["target"], cur)[0]

    mean_rem = survival_baseline(train, cur, e, cap, horizon)[0]
    out = {"time_to_change/survival": float(np.abs(mean_rem - true_rem).mean())}
    out["change/hold"] = acc(np.full(len(cur), horizon + 1), w["next"])
    for name, (d, stretch) in medians.items():
        rem = survival_baseline(d, cur, e, cap, horizon, stretch, 0.5)[0]
        out[f"time_to_change/{name}"] = float(np.abs(rem - true_rem).mean())
        out[f"change/next_known+{name}"] = acc(np.round(rem), w["next"])
    out["change/time_known+grammar"] = acc(w["remaining"], successors(follow)[cur])
    return out


# ---------------------------------------------------------------- trajectories with their uncertainty
# paths [N, K, T_pred, 6] (mm; the two tooltips' xyz), weights as log-probabilities [N, K], endpoint spreads as
# per-axis standard deviations [N, K, 6] (a mixture of diagonal Gaussians at the horizon).

def tooltip_errors(paths: np.ndarray, true: np.ndarray) -> np.ndarray:
    """[N, K, P, 6] hypotheses, [N, P, 6] truth -> [N, K, P] Euclidean error, the mean of the two tooltips'."""
    d = (paths - true[:, None]).reshape(*paths.shape[:-1], 2, 3)
    return np.linalg.norm(d, axis=-1).mean(-1)


def min_of_k(paths: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Best-of-K: per window the smallest ADE and the smallest FDE over the K hypotheses (each minimised on its
    own, as Trajectron++ and Social-GAN report them). K = 1: ADE and FDE. Which K of a larger mixture (an
    ensemble's M x K modes): choose_hypotheses."""
    err = tooltip_errors(paths, true)
    return err.mean(-1).min(1), err[..., -1].min(1)


def draw_components(logw: np.ndarray, samples: int, rng) -> np.ndarray:
    """[N, K] log weights -> [N, samples]: the mixture component each of a window's draws comes from."""
    w = np.exp(logw - logw.max(1, keepdims=True))
    cum = np.cumsum(w / w.sum(1, keepdims=True), 1)
    return (rng.random((len(logw), samples, 1)) > cum[:, None]).sum(-1).clip(max=logw.shape[1] - 1)


HYPOTHESES = ("top", "cover")  # which k of a mixture's paths best-of-k reads: the k most likely, or k that cover it


def _spread_start(x: np.ndarray, first: np.ndarray, k: int, rng) -> np.ndarray:
    """k-means++: k starting centres [N, k, 6] among the draws x [N, S, 6], the first given [N, 6], each next one
    drawn with chance proportional to its squared distance from the nearest chosen so far."""
    n, samples, _ = x.shape
    c = np.repeat(first[:, None], k, 1)
    for j in range(1, k):
        gap = np.linalg.norm((x[:, :, None] - c[:, None, :j]).reshape(n, samples, j, 2, 3), axis=-1).mean(-1).min(-1)
        u = rng.random((n, 1)) * (gap ** 2).sum(1, keepdims=True)
        at = (np.cumsum(gap ** 2, 1) < u).sum(1).clip(max=samples - 1)
        c[:, j] = np.take_along_axis(x, at[:, None, None], 1)[:, 0]
    return c


def choose_hypotheses(paths: np.ndarray, logw: np.ndarray, sigma: np.ndarray, k: int, how: str = "top",
                      samples: int = 1024, iters: int = 10, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """k hypotheses [N, k, P, 6] and their log weights [N, k] out of a mixture ([N, K, P, 6] paths, [N, K] log
    weights, [N, K, 6] endpoint spreads). `top`: the k most likely modes. `cover`: the k endpoints of least
    expected best-of-k error under the mixture itself, found by Lloyd's algorithm on `samples` draws of its
    endpoint (each centre the per-tooltip geometric median of its cell, one Weiszfeld step an iteration; started
    twice, at the k most likely modes and as k-means++ does, the lower kept); each path is the mean of the modes
    its cell's draws came from (an empty cell: the most likely mode), shifted linearly in time to end at its
    centre; its weight, its cell's share of the draws. Likelihood-trained modes overlap where the next second is
    uncertain: `cover` spreads k guesses over what the mixture believes, without retraining it."""
    top = np.argsort(-logw, 1, kind="stable")[:, :k]
    pick = lambda a: np.take_along_axis(a, top.reshape(*top.shape, *(1,) * (a.ndim - 2)), 1)  # noqa: E731
    if how == "top":
        return pick(paths), pick(logw)
    n, K, P, _ = paths.shape
    if n > 512:  # in blocks: the draws' distances to the centres are [n, samples, k, 2]
        parts = [choose_hypotheses(paths[i:i + 512], logw[i:i + 512], sigma[i:i + 512], k, how, samples, iters, seed)
                 for i in range(0, n, 512)]
        return np.concatenate([p for p, _ in parts]), np.concatenate([lw for _, lw in parts])
    rng = np.random.default_rng(seed)
    comp = draw_components(logw, samples, rng)
    end = np.take_along_axis(paths[:, :, -1], comp[..., None], 1)  # [N, S, 6]
    x = end + np.take_along_axis(sigma, comp[..., None], 1) * rng.standard_normal(end.shape)
    xs = [x[..., :3], x[..., 3:]]  # per tooltip [N, S, 3]
    sq = [(t ** 2).sum(-1, keepdims=True) for t in xs]

    def dist(c):  # [N, S, k, 2]: each draw's distance to each centre, per tooltip (batched matmuls, not [N,S,k,6])
        return np.stack([np.sqrt(np.maximum(q - 2 * t @ ct.transpose(0, 2, 1) + (ct ** 2).sum(-1)[:, None], 0))
                         for t, q, ct in zip(xs, sq, (c[..., :3], c[..., 3:]))], -1)

    best = None
    for c in (pick(paths)[:, :, -1].copy(), _spread_start(x, pick(paths)[:, 0, -1], k, rng)):  # [N, k, 6] each
        for _ in range(iters):
            d = dist(c)
            cell = np.eye(k)[d.mean(-1).argmin(-1)]  # [N, S, k]
            for tool in (0, 1):
                inv = (cell / np.maximum(d[..., tool], 1e-6)).transpose(0, 2, 1)  # Weiszfeld: 1 / distance, in the cell
                num, den = inv @ xs[tool], inv.sum(-1, keepdims=True)
                old = c[..., 3 * tool: 3 * tool + 3]
                c[..., 3 * tool: 3 * tool + 3] = np.where(den > 0, num / np.maximum(den, 1e-12), old)
        d = dist(c).mean(-1)
        cost, cell = d.min(-1).mean(1), np.eye(k)[d.argmin(-1)]  # expected best-of-k on the draws
        if best is None:
            best = [cost, c, cell]
        else:  # per window, the start that ended lower
            win = cost < best[0]
            best = [np.where(win, cost, best[0]), np.where(win[:, None, None], c, best[1]),
                    np.where(win[:, None, None], cell, best[2])]
    _, c, cell = best
    share = cell.transpose(0, 2, 1) @ np.eye(K)[comp]  # draws of cell j from mode m
    count = share.sum(-1)
    lonely = count == 0
    share[lonely] = np.eye(K)[top][lonely]
    base = np.einsum("nkm,nmpd->nkpd", share / share.sum(-1, keepdims=True), paths)
    ramp = (np.arange(1, P + 1) / P)[None, None, :, None]
    out = base + (c - base[:, :, -1])[:, :, None] * ramp
    return out, np.log(np.maximum(count, 0.5) / samples)


def _log_normal(x: np.ndarray, mu: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """log N(x | mu, diag sigma^2), summed over the last axis."""
    return (-0.5 * ((x - mu) / sigma) ** 2 - np.log(sigma) - 0.5 * np.log(2 * np.pi)).sum(-1)


def mixture_logpdf(x: np.ndarray, mu: np.ndarray, sigma: np.ndarray, logw: np.ndarray) -> np.ndarray:
    """[N, ..., D] points under each window's mixture ([N, K, D] means and spreads, [N, K] log weights)."""
    extra = x.ndim - 2
    shape = (mu.shape[0],) + (1,) * extra + mu.shape[1:]
    lp = _log_normal(x[..., None, :], mu.reshape(shape), sigma.reshape(shape)) + logw.reshape(shape[:-1])
    top = lp.max(-1, keepdims=True)
    return (top + np.log(np.exp(lp - top).sum(-1, keepdims=True)))[..., 0]


def endpoint_nll(end: np.ndarray, mu: np.ndarray, sigma: np.ndarray, logw: np.ndarray) -> np.ndarray:
    """[N] negative log-likelihood (nats, positions in mm) of the true endpoints of both tooltips (6 numbers)."""
    return -mixture_logpdf(end, mu, sigma, logw)


def coverage(end: np.ndarray, mu: np.ndarray, sigma: np.ndarray, logw: np.ndarray, levels=(0.5, 0.9),
             samples: int = 400, seed: int = 0) -> dict[float, float]:
    """The fraction of true endpoints inside each level's highest-density region of the forecast, per tooltip
    (its 3-D marginal) and averaged over the two: the region holds the points whose density is above the
    (1 - level) quantile of the density of draws from the forecast (exact in the limit of many draws)."""
    rng = np.random.default_rng(seed)
    n = len(mu)
    comp = draw_components(logw, samples, rng)  # [N, S]
    inside = {lv: [] for lv in levels}
    for tool in (slice(0, 3), slice(3, 6)):
        m, s = mu[..., tool], sigma[..., tool]
        pick = np.take_along_axis(m, comp[..., None], 1), np.take_along_axis(s, comp[..., None], 1)
        draws = pick[0] + pick[1] * rng.standard_normal((n, samples, 3))
        lp_draws, lp_true = mixture_logpdf(draws, m, s, logw), mixture_logpdf(end[:, tool], m, s, logw)
        for lv in levels:
            inside[lv].append(lp_true >= np.quantile(lp_draws, 1 - lv, axis=1))
    return {lv: float(np.mean(v)) for lv, v in inside.items()}
