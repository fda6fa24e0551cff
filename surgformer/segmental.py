"""Whole-trial gesture labels and segmental metrics.

A model scores windows; researchers judge recognisers on whole trials. Each test trial gets one label per frame
(at the model's rate), two ways:
  online   frame f takes the label of the last output step of the window whose last output is f: available
           live, using no frame after f (the first frames of a trial, before a full window, stay unlabelled);
  offline  the probabilities of every window output covering f are averaged (uses later frames).
Metrics per trial, then the mean over trials: frame accuracy, edit score (segmental Levenshtein distance,
normalised: Lea et al. 2016) and F1@{10,25,50} (segment IoU thresholds, as in MS-TCN, Farha & Gall 2019).
All are fractions in [0, 1] and count every class, including 0 (frames in no transcription segment). Where a
dataset declares a label of no gesture (data.table.background, class 0) each is also given without it, as
MS-TCN's evaluation does with its `bg_class` (`..._no_bg`): accuracy on the frames of a gesture, edit and F1
over the gesture segments alone.
"""

from __future__ import annotations

import numpy as np

NONE = -1  # a frame without an estimate
OVERLAPS = (0.10, 0.25, 0.50)


def segments(labels) -> list[tuple[int, int, int]]:
    """Runs of equal labels as (label, start, end) with end exclusive."""
    y = np.asarray(labels)
    if y.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(y)) + 1
    starts, ends = np.r_[0, cuts], np.r_[cuts, y.size]
    return [(int(y[s]), int(s), int(e)) for s, e in zip(starts, ends)]


def _kept(labels, background: int | None) -> list[tuple[int, int, int]]:
    return [s for s in segments(labels) if s[0] != background]


def edit_score(pred, true, background: int | None = None) -> float:
    """1 - Levenshtein(segment labels of pred, of true) / the longer segment count; 1.0 for two empty inputs.
    background: its segments are left out of both."""
    p, t = [s[0] for s in _kept(pred, background)], [s[0] for s in _kept(true, background)]
    if not p and not t:
        return 1.0
    d = np.arange(len(t) + 1, dtype=np.int64)
    for i, a in enumerate(p, start=1):
        prev, d[0] = d.copy(), i
        for j, b in enumerate(t, start=1):
            d[j] = min(prev[j] + 1, d[j - 1] + 1, prev[j - 1] + (a != b))
    return 1.0 - float(d[len(t)]) / max(len(p), len(t))


def f1_at(pred, true, overlap: float, background: int | None = None) -> float:
    """F1 of segments: a predicted segment is a hit if its IoU with a not yet matched true segment of the same
    label is at least `overlap`; 1.0 for two empty inputs. background: its segments are left out of both."""
    p, t = _kept(pred, background), _kept(true, background)
    if not p and not t:
        return 1.0
    matched = np.zeros(len(t), dtype=bool)
    tp = 0
    for label, s, e in p:
        best, best_iou = -1, -1.0
        for j, (tl, ts, te) in enumerate(t):
            if tl != label:
                continue
            inter, union = min(e, te) - max(s, ts), max(e, te) - min(s, ts)
            if inter / union > best_iou:
                best, best_iou = j, inter / union
        if best >= 0 and best_iou >= overlap and not matched[best]:
            matched[best], tp = True, tp + 1
    fp, fn = len(p) - tp, len(t) - tp
    return 0.0 if tp == 0 else 2 * tp / (2 * tp + fp + fn)


def frame_labels(frames: np.ndarray, probs: np.ndarray, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """frames [W,T]: the trial frame each window output covers (increasing along T); probs [W,T,C].
    Returns (online, offline) labels [n_frames], NONE where no window gives one."""
    online = np.full(n_frames, NONE, dtype=np.int64)
    online[frames[:, -1]] = probs[:, -1].argmax(-1)
    total = np.zeros((n_frames, probs.shape[-1]))
    np.add.at(total, frames.ravel(), probs.reshape(-1, probs.shape[-1]))
    covered = total.sum(-1) > 0
    offline = np.where(covered, total.argmax(-1), NONE)
    return online, offline


def trial_metrics(pred: np.ndarray, true: np.ndarray, background: int | None = None) -> dict[str, float]:
    """Metrics of one trial on the frames that have an estimate; with `background`, also without it."""
    keep = pred != NONE
    p, t = pred[keep], true[keep]
    out = {"frame_acc": float((p == t).mean()) if p.size else float("nan"), "edit": edit_score(p, t)}
    out.update({f"f1@{round(k * 100)}": f1_at(p, t, k) for k in OVERLAPS})
    if background is not None:
        fg = t != background
        out["frame_acc_no_bg"] = float((p[fg] == t[fg]).mean()) if fg.any() else float("nan")
        out["edit_no_bg"] = edit_score(p, t, background)
        out.update({f"f1@{round(k * 100)}_no_bg": f1_at(p, t, k, background) for k in OVERLAPS})
    return out


def whole_trials(outputs: dict[str, np.ndarray], seqs, first_output: int,
                 background: int | None = None) -> tuple[dict, dict]:
    """Per-trial labels and metrics from a gesture task's test outputs (keys trial, t, probs [W,T,C]).
    first_output: output step 0 of a window lies this many samples after its first observed sample
    (recognition 0, prediction T_obs). Returns ({trial name: {labels...}}, {metric: mean over trials})."""
    trials, rows = {}, []
    steps = np.arange(outputs["probs"].shape[1])
    for i in np.unique(outputs["trial"]):
        sel = outputs["trial"] == i
        n = seqs.length(i)
        frames = outputs["t"][sel][:, None] + first_output + steps
        online, offline = frame_labels(frames, outputs["probs"][sel], n)
        true = seqs.labels[seqs.rows(i)]
        m = {f"{mode}/{k}": v for mode, lab in (("online", online), ("offline", offline))
             for k, v in trial_metrics(lab, true, background).items()}
        trials[seqs.names[i]] = {"online": online, "offline": offline, "true": true, "metrics": m}
        rows.append(m)
    mean = {f"test/trial/{k}": float(np.nanmean([r[k] for r in rows])) for k in rows[0]} if rows else {}
    return trials, mean
