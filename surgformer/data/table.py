"""Recordings in other layouts (`data=table`): CSV or Parquet files with a header, one recording each, read
through a column map and resampled from their own timestamps (or their rate) to 30 Hz and 19 columns a body
plus one a channel (surgformer/data/channels.py), so every task, model, annotate and stream read them as they
read JIGSAWS.

A recording at 50 or 100 Hz, with jittered timestamps or dropped samples, becomes a 30 Hz grid from its first
timestamp: positions, velocities and gripper angles are interpolated linearly, rotations along the shorter arc
(quaternions, normalised) or entry by entry and projected back onto a rotation (matrices). A field left out of
the map is derived where the rest determines it (linear velocity from positions, angular velocity from
rotations, in the tool's frame) and otherwise constant (identity rotation, gripper 0), said once per load.
Segment labels are an optional second table beside each recording (`<stem><labels>`, columns start, end,
gesture: times on the recording's clock, end exclusive). Users come from a column or the file name (`pattern`),
so LOUO works.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import re
from pathlib import Path

import numpy as np

from surgformer.data.cache import CACHE_VERSION, cached_parse, default_cache_dir
from surgformer.data.labels import parse_labels, vocabulary
from surgformer.data.rotations import angular_velocity, euler_to_matrix, matrix_to_quat, quat_to_matrix, turn_angles
from surgformer.data.schema import PLAUSIBLE, DataError, Issue, TaskData, Trial
from surgformer.data.table_map import UNITS, TableSpec

HZ = 30
MAX_TURN_RAD_S = 50.0  # faster than any wrist turns (about 8 turns a second)
TABLE_VERSION = 4  # bump when parse_table's output changes: cached parses of older versions are not used
# ---------------------------------------------------------------- reading one table

def _read_csv(path: str, data: bytes, spec: TableSpec) -> tuple[np.ndarray, list[int], list[Issue], dict]:
    """The needed columns as float64 [rows, needed] (NaN where a cell is not a number), each row's line number,
    the issues, and the user column's first value."""
    text = data.decode("utf-8", errors="replace")
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None:
        raise DataError(f"{path}: empty file (expected a header row naming the columns)")
    header = [h.strip() for h in header]
    if err := spec.missing(path, header, ":1"):
        raise err
    numeric = [header.index(c) for c in spec.needed if c != spec.user]
    user_col = header.index(spec.user) if spec.user else None
    rows, lines, issues, users = [], [], [], {}
    for no, cells in enumerate(reader, start=2):
        if not cells or not any(c.strip() for c in cells):
            continue
        if len(cells) != len(header):
            issues.append(Issue(path, no, f"expected {len(header)} cells, found {len(cells)}", "skipped"))
            continue
        vals = []
        for i in numeric:
            try:
                vals.append(float(cells[i]))
            except ValueError:
                vals.append(math.nan)
        rows.append(vals)
        lines.append(no)
        if user_col is not None:
            users.setdefault(cells[user_col].strip(), no)
    return np.array(rows, dtype=np.float64).reshape(len(rows), len(numeric)), lines, issues, users


def _read_parquet(path: str, data: bytes, spec: TableSpec):
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise DataError(f"{path}: reading Parquet needs pyarrow (pip install pyarrow)") from None
    try:
        table = pq.read_table(io.BytesIO(data))
    except Exception as e:  # pyarrow's own error kinds: a damaged or foreign file
        raise DataError(f"{path}: not a readable Parquet file ({str(e).splitlines()[0][:100]})") from None
    if err := spec.missing(path, table.column_names):
        raise err
    cols = []
    for c in spec.needed:
        if c == spec.user:
            continue
        try:
            cols.append(table.column(c).to_numpy(zero_copy_only=False).astype(np.float64))
        except (TypeError, ValueError):
            raise DataError(f"{path}: column {c!r} is not numeric") from None
    arr = np.stack(cols, 1) if cols else np.zeros((table.num_rows, 0))
    users = {}
    if spec.user:
        for no, u in enumerate(table.column(spec.user).to_pylist(), start=1):
            users.setdefault(str(u), no)
    return arr, list(range(1, table.num_rows + 1)), [], users


def _rows(path: str, data: bytes, spec: TableSpec):
    """The file's rows (the time column first: with data.table.hz, a row's place in the file at that rate), their
    line (row) numbers, the issues, the user column's values, and what a row is called."""
    read = _read_parquet if path.endswith(".parquet") else _read_csv
    arr, lines, issues, users = read(path, data, spec)
    if spec.hz:
        arr = np.c_[(np.asarray(lines, float) - (lines[0] if lines else 0)) / spec.hz / UNITS[spec.time_unit], arr]
    return arr, lines, issues, users, "row" if read is _read_parquet else "line"


def parse_table(path: str, data: bytes, spec: TableSpec, max_bad_fraction: float = 0.05):
    """One recording -> (kinematics float32 [frames at 30 Hz, the layout's width], issues, info: t0 (s, the first
    usable row's time), user, span (s, the first and last row's times, usable or not)). Kept whole: the row checks
    in the order a reader meets them, each defect named with its line as it is found."""
    arr, lines, issues, users, where = _rows(path, data, spec)
    if len(users) > 1:
        (u0, _), (u1, no) = list(users.items())[:2]
        raise DataError(f"{path}:{no}: user column {spec.user!r} changes from {u0!r} to {u1!r} (one recording, "
                        "one surgeon)")
    names = ([spec.time] if spec.hz else []) + spec.needed[: arr.shape[1]]
    bad = ~np.isfinite(arr).all(1)
    for i in np.flatnonzero(bad)[:20]:
        col = names[int(np.flatnonzero(~np.isfinite(arr[i]))[0])]
        issues.append(Issue(path, lines[i], f"column {col!r}: not a finite number; {where} dropped", "repaired"))
    for i, what in implausible_rows(arr, names, spec, bad):  # readings no sensor gives: dropped like NaN rows
        bad[i] = True
        issues.append(Issue(path, lines[i], f"{what}; {where} dropped", "repaired"))
    t = arr[:, 0] * UNITS[spec.time_unit]
    keep = ~bad
    last = -math.inf
    for i in np.flatnonzero(keep):  # timestamps must increase: an earlier or repeated one is dropped
        if t[i] <= last:
            keep[i] = False
            issues.append(Issue(path, lines[i], f"timestamp {arr[i, 0]:g} is not after the previous row's; "
                                                f"{where} dropped", "repaired"))
        else:
            last = t[i]
    n_bad = int((~keep).sum()) + sum(1 for i in issues if i.action == "skipped")
    total = len(arr) + sum(1 for i in issues if i.action == "skipped")
    if keep.sum() < 2:
        raise DataError(f"{path}: fewer than 2 usable rows ({total} rows with a header naming the mapped columns)")
    if n_bad > max_bad_fraction * total:
        first = min(issues, key=lambda i: i.line or 0)
        raise DataError(f"{path}: {n_bad} of {total} rows are unusable (more than {max_bad_fraction:.0%}); first "
                        f"at {where} {first.line}: {first.message}")
    clock = t[np.isfinite(t)]  # the recording's own span, its unusable first and last rows included
    t, arr, lines = t[keep], arr[keep], [n for n, k in zip(lines, keep) if k]
    gaps = np.flatnonzero(np.diff(t) > spec.max_gap_s)
    for i in gaps[:5]:
        issues.append(Issue(path, lines[i + 1], f"{t[i + 1] - t[i]:.2f} s since the previous sample ({where} "
                                                f"{lines[i]}); interpolated across", "repaired"))
    issues += rotation_jumps(path, t, arr, lines, names, spec, where)
    grid = t[0] + np.arange(int(math.floor((t[-1] - t[0]) * HZ + 1e-3)) + 1) / HZ  # timestamps are rounded
    if len(grid) < 2:
        raise DataError(f"{path}: the recording spans {t[-1] - t[0]:.3f} s, less than two 30 Hz frames")
    layout = spec.layout
    kin = np.zeros((len(grid), layout.width))
    col = {n: j for j, n in enumerate(names)}  # a column mapped twice reads the same values
    for m, fields in spec.columns.items():
        base = 19 * layout.bodies.index(m)
        take = {f: np.stack([np.interp(grid, t, arr[:, col[c]]) for c in cs], 1) for f, cs in fields.items()
                if f not in ("quat", "rot")}
        rot = _rotations(grid, t, arr, col, fields, spec)
        kin[:, base:base + 3] = take["pos"]
        kin[:, base + 3:base + 12] = rot.reshape(len(grid), 9)
        kin[:, base + 12:base + 15] = take["vel"] if "vel" in take else np.gradient(take["pos"], 1 / HZ, axis=0)
        kin[:, base + 15:base + 18] = take["angvel"] if "angvel" in take else angular_velocity(rot, HZ)
        kin[:, base + 18] = take["grip"][:, 0] if "grip" in take else 0.0
    for k, c in enumerate((spec.channels or {}).values()):
        kin[:, 19 * len(layout.bodies) + k] = np.interp(grid, t, arr[:, col[c]])
    user = next(iter(users), None)
    span = (float(clock[0]), float(clock[-1]))
    return kin.astype(np.float32), issues, {"t0": float(t[0]), "user": user, "span": span}


def implausible_rows(arr: np.ndarray, names: list[str], spec: TableSpec, bad: np.ndarray) -> list[tuple[int, str]]:
    """(row, what) for the finite rows holding a value beyond PLAUSIBLE for its field, or a quaternion of
    (near) zero norm, which no rotation has."""
    col = {n: j for j, n in enumerate(names)}
    out = {}
    for fields in spec.columns.values():
        for f, cs in (fields or {}).items():
            cs = [cs] if isinstance(cs, str) else cs
            idx = [col[c] for c in cs if c in col]
            if not idx:
                continue
            v = arr[:, idx]
            with np.errstate(invalid="ignore"):
                far = (np.abs(v) > PLAUSIBLE.get(f, 1.5)).any(1) & ~bad
            for i in np.flatnonzero(far):
                out.setdefault(int(i), f"column {cs[int(np.argmax(np.abs(v[i])))]!r}: implausible {f} value "
                                       f"{np.abs(v[i]).max():.3g} (beyond ±{PLAUSIBLE.get(f, 1.5):g})")
            if f == "quat":
                for i in np.flatnonzero((np.linalg.norm(v, axis=1) < 1e-6) & ~bad):
                    out.setdefault(int(i), f"columns {', '.join(map(repr, cs))}: a quaternion of zero norm")
    return sorted(out.items())


def rotation_jumps(path, t, arr, lines, names, spec: TableSpec, where: str) -> list[Issue]:
    """A body whose orientation turns faster than MAX_TURN_RAD_S from one sample to the next (no hand or tool
    does; a wrapped angle converted by hand, a swapped column): named with the line, at most five a body."""
    col, out = {n: j for j, n in enumerate(names)}, []
    for m, fields in spec.columns.items():
        if not {"rot", "quat", "euler"} & set(fields) or len(t) < 2:
            continue
        r = _rotations(t, t, arr, col, fields, spec)  # at the samples themselves
        rate = turn_angles(r) / np.diff(t)
        for i in np.flatnonzero(rate > MAX_TURN_RAD_S)[:5]:
            out.append(Issue(path, lines[i + 1], f"{m} turns {math.degrees(turn_angles(r[i:i + 2])[0]):.0f} "
                                                 f"degrees since the previous sample ({where} {lines[i]}): a "
                                                 "wrapped or mislabelled angle?", "note"))
    return out


def _rotations(grid, t, arr, col, fields, spec: TableSpec) -> np.ndarray:
    """[frames, 3, 3] rotations on the grid: quaternions (and Euler angles) along the shorter arc, normalised
    (nlerp); matrices entry by entry, then the nearest rotation (SVD); identity where none is mapped."""
    if "quat" in fields or "euler" in fields:  # Euler angles: as quaternions (a wrapped angle is no jump)
        q = arr[:, [col[c] for c in fields["quat"]]] if "quat" in fields else matrix_to_quat(euler_to_matrix(
            arr[:, [col[c] for c in fields["euler"]]], spec.euler, spec.euler_unit == "deg"))
        q /= np.linalg.norm(q, axis=1, keepdims=True).clip(1e-12)
        flip = np.cumprod(np.r_[1.0, np.sign(np.einsum("ij,ij->i", q[1:], q[:-1]) + 1e-12)])
        q = q * flip[:, None]  # q and -q are one rotation: keep neighbours on the same side
        qi = np.stack([np.interp(grid, t, q[:, j]) for j in range(4)], 1)
        return quat_to_matrix(qi / np.linalg.norm(qi, axis=1, keepdims=True).clip(1e-12))
    if "rot" in fields:
        r = np.stack([np.interp(grid, t, arr[:, col[c]]) for c in fields["rot"]], 1).reshape(-1, 3, 3)
        u, _, vt = np.linalg.svd(r)
        d = np.sign(np.linalg.det(u @ vt))
        u[:, :, 2] *= d[:, None]
        return u @ vt
    return np.broadcast_to(np.eye(3), (len(grid), 3, 3)).copy()


# ---------------------------------------------------------------- a folder of recordings

SUFFIXES = (".csv", ".parquet")


def read_any(path: Path, spec: TableSpec | None, max_bad_fraction: float = 0.05):
    """A recording of either layout -> (kinematics at 30 Hz, issues, info): a CSV/Parquet table
    through `spec`, anything else as a JIGSAWS kinematics file (info {})."""
    from surgformer.data.jigsaws import parse_kinematics

    if path.suffix not in SUFFIXES:
        return (*parse_kinematics(str(path), path.read_bytes(), max_bad_fraction), {})
    if spec is None:
        raise DataError(f"{path}: a table, but the model was not trained on data=table: pass --table MAP.yaml "
                        "(its data.table column map; 'default': what `python -m surgformer.data --write-table` "
                        "writes)")
    return parse_table(str(path), path.read_bytes(), spec, max_bad_fraction)


def labels_beside(path: Path, spec: TableSpec | None, info: dict, n_frames: int):
    """A table recording's label table, as per-frame labels and issues; None where there is none."""
    lab = path.with_name(path.stem + spec.labels) if spec and spec.labels and path.suffix in SUFFIXES else None
    if lab is None or not lab.is_file():
        return None
    return parse_labels(str(lab), lab.read_text(errors="replace"), info["t0"], n_frames, UNITS[spec.time_unit],
                        spec)

def recording_files(root: Path, spec: TableSpec) -> list[Path]:
    return sorted(p for p in root.glob(spec.files) if p.is_file() and not p.name.startswith(".")
                  and not (spec.labels and p.name.endswith(spec.labels)))


def read_recording(path: str | Path, spec: TableSpec, max_bad_fraction: float = 0.05, cache: Path | None = None):
    """One recording file (CSV or Parquet) -> (kinematics at 30 Hz, issues, info); parsed through the
    same content-hash cache as JIGSAWS files, keyed by the column map too."""
    salt = json.dumps(spec.as_dict(), sort_keys=True)
    return cached_parse(Path(path), cache, f"table{TABLE_VERSION}-{salt}-{max_bad_fraction:g}",
                        lambda p, data: parse_table(p, data, spec, max_bad_fraction))


def load_table(root: str | Path, task: str, table: dict | None, cache_dir: str | Path | None = None,
               use_cache: bool = True, max_bad_fraction: float = 0.05) -> TaskData:
    """Every recording under `root` matching data.table.files, as trials of `task` (their names: the file stems).
    Kept whole: one pass over the recordings, each defect added to the same issue list as it is found."""
    spec = TableSpec.from_config(table)
    root = Path(root).expanduser()
    if not root.is_dir():
        raise DataError(f"data.root {root}: no such folder (data=table reads the recordings in it)")
    files = recording_files(root, spec)
    if not files:
        raise DataError(f"{root}: no file matches data.table.files={spec.files!r} (found "
                        f"{', '.join(sorted(p.name for p in root.iterdir())[:8]) or 'nothing'})")
    if spec.gestures == "auto":  # the label tables' own names: read them first, then every table through them
        spec = dataclasses.replace(spec, gestures=vocabulary([p for f in files if (p := f.with_name(
            f.stem + spec.labels)).is_file()] if spec.labels else [], spec))
    cache = ((Path(cache_dir).expanduser() if cache_dir else default_cache_dir()) / "parsed" / CACHE_VERSION
             if use_cache else None)
    pattern = re.compile(spec.pattern)
    issues, trials, unlabelled, count = [], [], [], {}
    for m, fields in spec.columns.items():
        if fields:
            what = {"vel": "linear velocity (derived from positions)",
                    "angvel": "angular velocity (derived from rotations)", "grip": "gripper angle (0)"}
            absent = [w for f, w in what.items() if f not in fields]
            if not {"rot", "quat", "euler"} & set(fields):
                absent = ["rotation (identity)"] + [w.replace("derived from rotations", "0") for w in absent]
            if absent:
                issues.append(Issue(str(root), None, f"data.table.columns.{m} maps no {', '.join(absent)}", "note"))
    for path in files:
        try:
            kin, kin_issues, info = read_recording(path, spec, max_bad_fraction, cache)
        except (DataError, OSError) as e:
            m = re.match(rf"{re.escape(str(path))}:(\d+): ", str(e))
            issues.append(Issue(str(path), int(m.group(1)) if m else None,
                                str(e)[m.end():] if m else str(e).removeprefix(f"{path}: "), "skipped"))
            continue
        issues += kin_issues
        found = pattern.search(path.stem)
        user = info["user"] or (found.group("user") if found and "user" in found.groupdict() else None)
        if not user:
            issues.append(Issue(str(path), None, f"file name does not match data.table.pattern={spec.pattern!r} "
                                                 "(no user)", "skipped"))
            continue
        count[user] = count.get(user, 0) + 1
        trial_no = found.groupdict().get("trial") if found else None
        extra = {k: v for k, v in (found.groupdict() if found else {}).items() if k not in ("user", "trial") and v}
        trial = Trial(task, user, int(trial_no) if trial_no else count[user], kin, None, stem=path.stem, fields=extra)
        found = labels_beside(path, spec, info, len(kin))
        if found is None:
            unlabelled.append(trial)
            continue
        labels, lab_issues = found
        issues += lab_issues
        if labels.any():
            trial.labels = labels
            trials.append(trial)
        else:
            issues.append(Issue(str(path.stem + spec.labels), None, "label table labels no frame: unlabelled",
                                "skipped"))
            unlabelled.append(trial)
    stems = {p.stem for p in files}
    for lab in sorted(root.glob("*" + spec.labels)) if spec.labels else []:
        if (stem := lab.name[: -len(spec.labels)]) not in stems:
            issues.append(Issue(str(lab), None, f"a label table without its recording (no {stem}.* matching "
                                                f"data.table.files={spec.files!r}): not read", "skipped"))
    if not trials:
        raise DataError(f"{root}: no usable labelled recording (a table and its {spec.labels} label table); "
                        "problems found:\n" + "\n".join(f"  {i}" for i in issues))
    if unlabelled:
        issues.append(Issue(str(root), None, f"{len(unlabelled)} recording(s) without a label table: unlabelled, "
                                             "not used for supervised tasks", "note"))
    return TaskData(root, task, trials, unlabelled, issues, layout=spec.layout, class_names=spec.names())

