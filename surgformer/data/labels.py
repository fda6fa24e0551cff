"""A table recording's segment labels (`data=table`, `<stem><labels>` beside it): time-stamped or frame-indexed
rows in the dataset's own vocabulary, read into per-frame classes through the JIGSAWS transcription parser, so
clipping, overlaps and unknown labels are reported as there."""

from __future__ import annotations

import math
import re

import numpy as np

from surgformer.data.jigsaws import parse_transcription
from surgformer.data.schema import N_CLASSES, DataError, Issue
from surgformer.data.table_map import TableSpec
from surgformer.data.windows import RAW_HZ as HZ  # the frames labels are read onto


def vocabulary(tables: list, spec: TableSpec) -> list[str]:
    """data.table.gestures=auto: the labels the label tables (paths) name, less the background, in natural order
    (G2 before G10, reach before release), each a class."""
    found = set()
    for path in tables:
        if (read := label_rows(str(path), path.read_text(errors="replace"))) is not None:
            body, (_, _, g_i), _ = read
            found |= {cells[g_i].strip() for _, cells in body if len(cells) > g_i and cells[g_i].strip()}
    found.discard(str(spec.background))
    names = sorted(found, key=lambda n: [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", n)])
    if not 1 <= len(names) < N_CLASSES:
        raise DataError(f"data.table.gestures=auto: the label tables name {len(names)} labels besides the "
                        f"background ({', '.join(names[:20])}); a model tells 1 to {N_CLASSES - 1} apart: list them")
    return names


def label_rows(path: str, text: str) -> tuple[list, tuple[int, int, int], bool] | None:
    """A label table's rows [(line number, cells)] (CSV or whitespace), the columns of start, end and label and
    whether a header names them (without one: frame-indexed rows start end label); None for an empty table."""
    rows = [r.split(",") if "," in r else r.split() for r in text.splitlines()]
    if not any(rows):
        return None
    header = [h.strip().lower() for h in rows[0]]
    named = "start" in header
    if named and not ({"start", "end"} <= set(header) and {"gesture", "label"} & set(header)):
        raise DataError(f"{path}:1: a label table's header names start, end and gesture (or label); got {rows[0]!r}")
    columns = tuple(header.index(k) for k in ("start", "end", "gesture" if "gesture" in header else "label")) \
        if named else (0, 1, 2)
    return list(enumerate(rows[1:] if named else rows, start=2 if named else 1)), columns, named


def parse_labels(path: str, text: str, t0: float, n_frames: int, unit: float = 1.0,
                 spec: TableSpec | None = None) -> tuple[np.ndarray, list[Issue]]:
    """Per-frame labels from a segment table: rows start, end, label (a header naming start, end and gesture or
    label; CSV or whitespace). Times in the recording's time unit, end exclusive; with data.table.label_frames
    (0 or 1) frame numbers of the recording's rows at data.table.hz, that base, end inclusive or exclusive
    (label_end). Labels: the dataset's names (data.table.gestures: class k + 1 for the k-th; background: the
    name of no gesture, class 0) or JIGSAWS's "G3" / "3". Frame k (time t0 + k/30) takes a segment's label when
    start <= t < end. The rows become JIGSAWS transcription lines at the same line numbers, so clipping, overlaps
    and unknown labels are handled (and reported) as in a JIGSAWS transcription."""
    if (read := label_rows(path, text)) is None:
        return np.zeros(n_frames, dtype=np.int64), [Issue(path, None, "empty label table", "skipped")]
    body, (s_i, e_i, g_i), named = read
    if not named and (spec is None or spec.label_frames is None):
        raise DataError(f"{path}:1: a label table's header names start, end and gesture; got {body[0][1]!r} (frame-"
                        "indexed rows without a header: set data.table.label_frames)")
    to_class = spec.class_of if spec is not None else TableSpec.jigsaws_class
    lines, issues, unknown = [""] if named else [], [], {}  # the header's line kept: the same line numbers
    for no, cells in body:
        try:
            start, end = (float(cells[i]) for i in (s_i, e_i))
            if spec is not None and spec.label_frames is not None:  # rows of the recording, at data.table.hz
                start, end = (start - spec.label_frames) / spec.hz, (end - spec.label_frames + (
                    spec.label_end == "inclusive")) / spec.hz
            else:
                start, end = start * unit, end * unit
            start, end, g = start - t0, end - t0, to_class(cells[g_i].strip())
        except (ValueError, IndexError):
            lines.append(",".join(cells))  # the transcription parser reports it, with this line number
            continue
        if g is None:  # said once per label below, not once a row
            unknown.setdefault(cells[g_i].strip(), []).append(no)
            lines.append("")
            continue
        # a time within a thousandth of a frame of a frame's is that frame's (times are written rounded)
        first, last = math.ceil(start * HZ - 1e-3), math.ceil(end * HZ - 1e-3) - 1
        if last < first and start < end:
            issues.append(Issue(path, no, f"segment {cells[s_i]}-{cells[e_i]} holds no 30 Hz frame", "skipped"))
            lines.append("")
            continue
        lines.append(f"{max(first, 0) + 1} {last + 1} G{g}" if g else "")  # background: class 0, as unlabelled
    known = ", ".join(map(str, spec.gestures)) if spec is not None and spec.gestures else "G1..G15"
    for label, at in unknown.items():
        issues.append(Issue(path, at[0], f"unknown label {label!r} on {len(at)} row(s) (the labels: {known}; a "
                                         "label for no gesture: data.table.background); its frames stay unlabelled",
                            "skipped"))
    labels, more = parse_transcription(path, "\n".join(lines), n_frames)
    return labels, sorted(issues + more, key=lambda i: i.line or 0)
