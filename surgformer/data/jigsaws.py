"""Reader for the JIGSAWS release layout, for any task, with defect reports and a parsed cache.

Layout (see the JIGSAWS readme):
    <root>/<Task>/kinematics/AllGestures/<Task>_<User><Trial>.txt   76 floats per row, 30 Hz
    <root>/<Task>/transcriptions/<Task>_<User><Trial>.txt           "start end G<k>", 1-based, inclusive
    <root>/<Task>/meta_file_<Task>.txt                              trial, skill N/I/E, GRS, 6 GRS items
    <root>/Experimental_setup/<Task>/unBalanced/GestureRecognition/UserOut/<k>_Out/itr_1/{Train,Test}.txt

Nothing here writes into the data folder. Every defect becomes an `Issue` naming the file and line; the
rest of the task is still loaded, and `TaskData.summary()` says what was used, repaired and skipped.
"""

from __future__ import annotations

import errno
import os
import re
import warnings
from pathlib import Path

import numpy as np

from surgformer.data.cache import CACHE_VERSION, cached_parse, default_cache_dir
from surgformer.data.channels import JIGSAWS
from surgformer.data.schema import (
    FIELDS,
    FLOAT32_MAX,
    N_CLASSES,
    N_COLS,
    DataError,
    Issue,
    TaskData,
    Trial,
)

_NAME = re.compile(r"^(?P<task>.+)_(?P<user>[A-Z])(?P<trial>\d{3})\.txt$")


# ---------------------------------------------------------------- kinematics

def parse_kinematics(path: str, data: bytes, max_bad_fraction: float = 0.05) -> tuple[np.ndarray, list[Issue]]:
    """Parse a 76-column kinematics file. Bad rows (wrong column count, non-numeric, NaN/inf, a value beyond
    PLAUSIBLE) are filled by linear interpolation along time so frame numbers stay aligned with the
    transcription; more than `max_bad_fraction` bad rows, or an empty file, raises DataError."""
    lines = data.split(b"\n")
    while lines and not lines[-1].strip():
        lines.pop()  # trailing blank lines are not rows
    if not lines:
        raise DataError(f"{path}: empty kinematics file (expected rows of {N_COLS} numbers)")
    body = b"\n".join(lines)
    arr = _parse_fast(body, len(lines))
    issues: list[Issue] = []
    if arr is None:
        arr, issues = _parse_slow(path, lines)
    with np.errstate(invalid="ignore"):
        huge = np.isfinite(arr) & (np.abs(arr) > FLOAT32_MAX)  # finite here, but inf once stored as float32
        limits = JIGSAWS.limits()[: arr.shape[1]]
        far = np.isfinite(arr) & ~huge & (np.abs(arr) > limits)  # e.g. 1e30 in metres
    bad = ~np.isfinite(arr).all(axis=1) | huge.any(axis=1) | far.any(axis=1)
    for start, end in _runs(np.flatnonzero(bad)):
        if not any(i.line is not None and start + 1 <= i.line <= end + 1 for i in issues):
            if huge[start].any():
                what = "value beyond float32's range (|x| > 3.4e38)"
            elif far[start].any():
                c = int(np.flatnonzero(far[start])[0])
                what = (f"implausible value {arr[start, c]:.3g} in column {c + 1} (a {_field(c)} reading beyond "
                        f"±{limits[c]:g})")
            else:
                what = "non-finite value (NaN/inf)"
            issues.append(Issue(path, start + 1, _rows(start, end) + what, "repaired"))
    if bad.all():  # whatever max_bad_fraction allows: nothing to interpolate from
        first = issues[0]
        raise DataError(f"{path}: no usable row ({len(arr)} rows, none of {N_COLS} finite numbers); first at line "
                        f"{first.line}: {first.message}")
    if bad.any():
        if bad.mean() > max_bad_fraction:
            first = issues[0]
            raise DataError(f"{path}: {int(bad.sum())} of {len(arr)} rows are unusable (more than "
                            f"{max_bad_fraction:.0%}); first at line {first.line}: {first.message}")
        fill_rows(arr, bad, range(N_COLS))
        issues = [Issue(i.path, i.line, i.message + "; filled by interpolation from neighbouring rows", i.action)
                  for i in issues]
    return arr.astype(np.float32), issues


def fill_rows(arr: np.ndarray, bad: np.ndarray, columns) -> None:
    """The rows marked `bad` of `arr` [rows, cols], in place: each column linearly interpolated along time from
    the good rows (the reader's repair; also the data module's for readings far outside the training range)."""
    good, rows = np.flatnonzero(~bad), np.flatnonzero(bad)
    for c in columns:
        arr[rows, c] = np.interp(rows, good, arr[good, c])


def _field(c: int) -> str:
    names = {"pos": "position (m)", "rot": "rotation matrix", "vel": "linear velocity (m/s)",
             "angvel": "angular velocity (rad/s)", "grip": "gripper angle (rad)"}
    return next(names[f] for f, cols in FIELDS.items() if c % 19 in cols)


def _parse_fast(body: bytes, n_rows: int) -> np.ndarray | None:
    """Vectorised parse; None whenever anything is off, so the slow path can say exactly what."""
    u = np.frombuffer(body, dtype=np.uint8)
    space = (u == 32) | ((u >= 9) & (u <= 13))  # what bytes.split() splits on
    starts = np.flatnonzero(~space & np.concatenate(([True], space[:-1])))  # where each token begins
    # tokens per row: those starting before each newline, less those before the previous one (a cumulative sum
    # over every byte took 2/3 of a trial's parse)
    counts = np.diff(np.searchsorted(starts, np.flatnonzero(u == 10)), prepend=0, append=len(starts))
    if len(counts) != n_rows or (counts != N_COLS).any():
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy warns when it stops at a token it cannot read
        try:
            values = np.fromstring(body, dtype=np.float64, sep=" ")
        except (DeprecationWarning, ValueError):
            return None
    if values.size != n_rows * N_COLS:
        return None
    return values.reshape(n_rows, N_COLS)


def _parse_slow(path: str, lines: list[bytes]) -> tuple[np.ndarray, list[Issue]]:
    arr = np.full((len(lines), N_COLS), np.nan)
    issues = []
    for i, raw in enumerate(lines):
        tokens = raw.decode("utf-8", errors="replace").split()
        if len(tokens) != N_COLS:
            issues.append(Issue(path, i + 1, f"expected {N_COLS} numbers, found {len(tokens)}", "repaired"))
            continue
        try:
            arr[i] = [float(t) for t in tokens]
        except ValueError:
            col = next(c for c, t in enumerate(tokens) if not _is_float(t))
            issues.append(Issue(path, i + 1, f"column {col + 1}: {tokens[col][:20]!r} is not a number", "repaired"))
            arr[i] = np.nan
    return arr, issues


def _is_float(token: str) -> bool:
    try:
        float(token)
        return True
    except ValueError:
        return False


def _runs(idx: np.ndarray) -> list[tuple[int, int]]:
    """Consecutive runs in sorted indices, as (first, last) Python ints (they end up in JSON)."""
    if idx.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(idx) > 1)
    return [(int(a), int(b)) for a, b in zip(idx[np.r_[0, cuts + 1]], idx[np.r_[cuts, idx.size - 1]])]


def _rows(start: int, end: int) -> str:
    return f"rows {start + 1}-{end + 1}: " if end > start else ""


# ---------------------------------------------------------------- transcriptions and meta

def parse_transcription(path: str, text: str, n_frames: int) -> tuple[np.ndarray, list[Issue]]:
    """Per-frame labels 0..15 from "start end G<k>" lines. Segments past the last frame are clipped,
    overlapping frames keep the earlier segment, reversed or malformed lines and unknown ids are skipped."""
    labels = np.zeros(n_frames, dtype=np.int64)
    owner = np.zeros(n_frames, dtype=np.int64)  # line that assigned each frame, 0 = none
    issues, unreadable = [], []
    for no, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        m = re.fullmatch(r"G(\d+)", fields[2]) if len(fields) == 3 else None
        if m is None or not (fields[0].isdigit() and fields[1].isdigit()):
            unreadable.append((no, line))
            continue
        start, end, g = int(fields[0]), int(fields[1]), int(m.group(1))
        if not 1 <= g < N_CLASSES:
            issues.append(Issue(path, no, f"unknown gesture id G{g} (expected G1..G{N_CLASSES - 1}); "
                                          "its frames stay unannotated", "skipped"))
            continue
        if start > end:
            issues.append(Issue(path, no, f"reversed segment {start} > {end}", "skipped"))
            continue
        if start < 1 or start > n_frames:
            issues.append(Issue(path, no, f"segment {start}-{end} starts outside the kinematics' frames "
                                          f"1..{n_frames}", "skipped"))
            continue
        if end > n_frames:
            issues.append(Issue(path, no, f"segment {start}-{end} ends past the kinematics' last frame "
                                          f"{n_frames}; clipped", "repaired"))
            end = n_frames
        seg = slice(start - 1, end)
        taken = owner[seg] > 0
        if taken.any():
            others = [int(o) for o in np.unique(owner[seg][taken])]
            what = f"line {others[0]}" if len(others) == 1 else "lines " + ", ".join(map(str, others))
            issues.append(Issue(path, no, f"segment {start}-{end} overlaps {what} on {int(taken.sum())} "
                                          "frames; they keep the earlier label", "repaired"))
        free = np.flatnonzero(~taken) + start - 1
        labels[free] = g
        owner[free] = no
    if len(unreadable) > 3:  # a binary or foreign file: one summary, not a message a line
        no, line = unreadable[0]
        issues.insert(0, Issue(path, no, f"{len(unreadable)} lines unreadable (expected 'start end G<k>'), first "
                                         f"at line {no}: {line.strip()[:40]!r}", "skipped"))
    else:
        issues[:0] = [Issue(path, no, f"expected 'start end G<k>', got {line.strip()[:40]!r}", "skipped")
                      for no, line in unreadable]
    return labels, sorted(issues, key=lambda i: i.line or 0)


def parse_meta(path: str, text: str) -> tuple[dict[str, tuple[str, int]], list[Issue]]:
    meta, issues = {}, []
    for no, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) < 3 or fields[1] not in ("N", "I", "E") or not fields[2].isdigit():
            issues.append(Issue(path, no, f"expected 'trial skill(N/I/E) GRS ...', got {line.strip()[:40]!r}",
                                "skipped"))
            continue
        meta[fields[0]] = (fields[1], int(fields[2]))
    return meta, issues


def _load_kinematics_cached(path: Path, cache: Path | None, max_bad_fraction: float):
    arr, issues, _ = cached_parse(path, cache, f"-{max_bad_fraction:g}",
                                  lambda p, data: (*parse_kinematics(p, data, max_bad_fraction), {}))
    return arr, issues


# ---------------------------------------------------------------- whole task

def load_task(root: str | os.PathLike, task: str, cache_dir: str | os.PathLike | None = None,
              use_cache: bool = True, max_bad_fraction: float = 0.05) -> TaskData:
    """Every trial of `task` under `root` (the JIGSAWS layout), each defect an Issue naming file and line.
    Kept whole: one pass over the folder in the order a reader checks it (files, pairs, meta, official split),
    each step adding to the same issue list."""
    root = Path(root).expanduser()
    tdir = root / task
    kin_dir, tr_dir = tdir / "kinematics" / "AllGestures", tdir / "transcriptions"
    if not kin_dir.is_dir() or not tr_dir.is_dir():
        present = sorted(p.name for p in root.iterdir()) if root.is_dir() else "nothing (not a folder)"
        raise DataError(
            f"{root} is not a JIGSAWS layout for task {task!r}: expected {kin_dir} (76-column kinematics "
            f"<Task>_<User><Trial>.txt) and {tr_dir} (transcriptions); found {present}")
    cache = None
    if use_cache:
        cache = Path(cache_dir).expanduser() if cache_dir else default_cache_dir()
        cache = cache / "parsed" / CACHE_VERSION
    issues: list[Issue] = []

    def names(folder: Path) -> dict[str, Path]:
        out = {}
        for p in sorted(folder.iterdir()):
            if not p.is_file() or not os.access(p, os.R_OK):  # a dangling or looping link, a folder, no permission
                issues.append(Issue(str(p), None, "not a readable regular file (" + _what(p) + ")", "skipped"))
                continue
            m = _NAME.match(p.name)
            if m and m.group("task") == task:
                out[p.stem] = p
            else:
                issues.append(Issue(str(p), None, f"file name is not {task}_<User letter><3-digit trial>.txt",
                                    "skipped"))
        return out

    kin_files, tr_files = names(kin_dir), names(tr_dir)
    meta_path = tdir / f"meta_file_{task}.txt"
    meta = {}
    if meta_path.is_file():
        meta, meta_issues = parse_meta(str(meta_path), meta_path.read_text(errors="replace"))
        issues += meta_issues
    else:
        issues.append(Issue(str(meta_path), None, "meta file missing: skill levels unknown", "note"))

    for name in sorted(set(tr_files) - set(kin_files)):
        issues.append(Issue(str(tr_files[name]), None, "transcription has no kinematics file", "skipped"))

    trials, unlabelled = [], []
    for name, path in kin_files.items():
        try:
            kin, kin_issues = _load_kinematics_cached(path, cache, max_bad_fraction)
        except OSError as e:  # unreadable after the listing (removed, permissions changed)
            issues.append(Issue(str(path), None, f"cannot be read: {e.strerror or e}", "skipped"))
            continue
        except DataError as e:  # the message names the file; the issue names it again, without nested tags
            issues.append(Issue(str(path), None, str(e).removeprefix(f"{path}: "), "skipped"))
            continue
        issues += kin_issues
        m = _NAME.match(path.name)
        skill, grs = meta.get(name, (None, None))
        trial = Trial(task, m.group("user"), int(m.group("trial")), kin, None, skill, grs)
        if name not in tr_files:
            issues.append(Issue(str(path), None, "kinematics have no transcription: unlabelled, not used for "
                                                 "supervised tasks", "skipped"))
            unlabelled.append(trial)
            continue
        tr_path = tr_files[name]
        labels, tr_issues = parse_transcription(str(tr_path), tr_path.read_text(errors="replace"), len(kin))
        issues += tr_issues
        if not labels.any():
            issues.append(Issue(str(tr_path), None, "transcription labels no frame: unlabelled", "skipped"))
            unlabelled.append(trial)
            continue
        trial.labels = labels
        trials.append(trial)

    if not trials:
        raise DataError(f"{tdir}: no usable labelled trial (kinematics and transcription pair); "
                        f"problems found:\n" + "\n".join(f"  {i}" for i in issues))
    data = TaskData(root, task, trials, unlabelled, issues)
    for names in data.copies:  # the split refuses to put them on both sides (TrialDataModule, WindowDataModule)
        data.issues.append(Issue(str(kin_dir), None, f"identical (or near-identical) kinematics under {len(names)} "
                                 f"names: {', '.join(names)}: one recording?", "note"))
    _check_official_split(data)
    return data


def _what(p: Path) -> str:
    if p.is_symlink():
        try:
            p.resolve(strict=True)
        except (RuntimeError, OSError) as e:  # Python < 3.13 says RuntimeError for a loop, later ELOOP
            if isinstance(e, RuntimeError) or e.errno == errno.ELOOP:
                return "a symbolic link that loops"
            return f"a symbolic link to {os.readlink(p)}, which does not exist"
    if p.is_dir():
        return "a folder"
    return "no read permission" if p.exists() else "gone"


def _check_official_split(data: TaskData) -> None:
    """Compare our LOUO folds (by user letter) with the release's UserOut Test lists, where present."""
    base = data.root / "Experimental_setup" / data.task / "unBalanced" / "GestureRecognition" / "UserOut"
    if not base.is_dir():
        return
    usable = {t.name: t for t in data.trials}
    for test in sorted(base.glob("*_Out/itr_1/Test.txt")):
        listed = []
        for no, line in enumerate(test.read_text(errors="replace").splitlines(), start=1):
            fields = line.split()
            if not fields:
                continue
            m = _NAME.match(fields[-1])
            if m:
                listed.append((no, fields[-1].removesuffix(".txt"), m.group("user")))
            else:
                data.issues.append(Issue(str(test), no, f"cannot read a trial name in {line.strip()[:60]!r}",
                                         "note"))
        fold_users = {user for _, _, user in listed}
        for no, name, user in listed:
            if name not in usable:
                data.issues.append(Issue(str(test), no, f"official split lists {name}, absent or unusable here",
                                         "note"))
            elif fold_users != {usable[name].user}:
                data.issues.append(Issue(str(test), no, f"official fold mixes users {sorted(fold_users)}; "
                                                        f"our LOUO fold for {name} is user {usable[name].user}",
                                         "note"))
            else:
                data.official_folds[name] = user
    missing = sorted(set(usable) - set(data.official_folds))
    for name in missing:
        data.issues.append(Issue(str(base), None, f"{name} is in no official Test list", "note"))
