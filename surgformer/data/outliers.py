"""Readings far outside what the training users' recordings hold: a value the reader cannot tell from data by
itself (it is finite and within a sensor's plausible magnitude), but that no training trial comes near, e.g. a
velocity in mm/s among m/s, or a corrupted sample. Such rows are bad rows, named and repaired as the reader
repairs NaN rows (linear interpolation along time), or the recording is refused past `max_bad_fraction`."""

from __future__ import annotations

import numpy as np

from surgformer.data.jigsaws import _rows, _runs, fill_rows
from surgformer.data.schema import DataError, Issue, Trial

FAR = 20.0  # spans of the training users' central 99.8% beyond which a reading is no recording's


def training_range(trials: list[Trial], columns: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Per column, the lowest and highest reading a reading may have: the training trials' 0.1-99.9 percentile
    range widened by FAR times its span on each side."""
    x = np.concatenate([t.kinematics[:, columns] for t in trials]).astype(np.float64)
    lo, hi = np.percentile(x, [0.1, 99.9], axis=0)
    span = np.maximum(hi - lo, 1e-6 * np.maximum(np.abs(lo), np.abs(hi)) + 1e-12)
    return lo - FAR * span, hi + FAR * span


def repair_far(trials: list[Trial], train: list[int], columns: list[int], max_bad_fraction: float) -> list[Issue]:
    """Repair, in place, every trial's rows with a model column outside the training range; the issues, one per
    run of rows, naming the recording, line, column and value. DataError for a recording past max_bad_fraction."""
    low, high = training_range([trials[i] for i in train], columns)
    issues = []
    for t in trials:
        x = t.kinematics[:, columns]
        out = (x < low) | (x > high)
        bad = out.any(1)
        if not bad.any():
            continue
        first = len(issues)
        for start, end in _runs(np.flatnonzero(bad)):
            j = int(np.flatnonzero(out[start])[0])
            issues.append(Issue(t.name, start + 1, f"{_rows(start, end)}value {x[start, j]:.4g} in column "
                                f"{columns[j] + 1} is far outside the training users' range [{low[j]:.4g}, "
                                f"{high[j]:.4g}]; filled by interpolation from neighbouring rows", "repaired"))
        if bad.mean() > max_bad_fraction or bad.all():
            i = issues[first]
            raise DataError(f"{t.name}: {int(bad.sum())} of {len(bad)} rows are far outside the training users' "
                            f"range (more than {max_bad_fraction:.0%}); first at line {i.line}: "
                            f"{i.message.split('; filled')[0]}: check its units and columns")
        fill_rows(t.kinematics, bad, columns)
    return issues
