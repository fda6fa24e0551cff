"""Folds as a dataset defines them (cv=files) or as K groups of its users (cv=group_kfold), beside LOUO and LOSO.

cv=files reads, for fold F, the recordings (or users) to test from a list file, and optionally the validation
ones, in either layout:
    <cv.dir>/<F>/test.txt [val.txt]                  a plain folder of folds
    <cv.dir>/<F>_Out/itr_1/Test.txt                  JIGSAWS's Experimental_setup/<Task>/.../UserOut layout
One entry per line, its last whitespace-separated word: a recording's name (a suffix such as .txt or .csv is
dropped, JIGSAWS's Knot_Tying_B001.txt included) or a user's name (all of that user's recordings).
cv=group_kfold splits the users, sorted by name, into cv.k groups round robin; fold F (1..k) tests group F.
Either way validation trials are whole trials of the other users (drawn with the seed, cv.val_frac) unless the
fold lists them, and a user is never on both sides.
"""

from __future__ import annotations

from pathlib import Path

from surgformer.data.schema import DataError

SUFFIXES = (".txt", ".csv", ".parquet")


def sweep_values(what: str, trials, cv: dict) -> str:
    """What a sweep runs cv.fold over, as a Hydra choice list: louo: every user (or cv.by's file-name field value);
    loso: every trial number; folds: the folds of cv=files or cv=group_kfold."""
    by = cv.get("by", "user")
    groups = [t.user if by == "user" else str(t.fields.get(by)) for t in trials]
    if what == "loso":
        return ",".join(str(n) for n in sorted({t.number for t in trials}))
    return ",".join(sorted(set(groups)) if what == "louo" else fold_names(cv, groups))


def fold_names(cv: dict, users: list[str]) -> list[str]:
    """The folds cv defines (a sweep over them: sweep=folds), in order."""
    if cv.get("name") not in ("files", "group_kfold"):
        raise DataError(f"sweep=folds sweeps cv=files or cv=group_kfold (got cv={cv.get('name')}; LOUO: sweep=louo)")
    if cv["name"] == "group_kfold":
        return [str(i) for i in range(1, _k(cv, users) + 1)]
    base = _dir(cv)
    plain = sorted(p.name for p in base.iterdir() if (p / "test.txt").is_file())
    jigsaws = sorted(p.name.removesuffix("_Out") for p in base.glob("*_Out") if (p / "itr_1" / "Test.txt").is_file())
    found = plain or jigsaws
    if not found:
        raise DataError(f"cv.dir={base}: no fold in it (expected <fold>/test.txt, or JIGSAWS's "
                        "<fold>_Out/itr_1/Test.txt)")
    return sorted(found, key=lambda f: (len(f), f))


def members(cv: dict, names: list[str], users: list[str]) -> tuple[list[int], list[int] | None, str]:
    """Fold cv.fold's test trials and its listed validation trials (None: none listed) as indices into `names`
    (the recordings, with their `users`), and what the fold is in words."""
    fold = str(cv.get("fold"))
    if cv["name"] == "group_kfold":
        k = _k(cv, users)
        if fold not in fold_names(cv, users):
            raise DataError(f"cv.fold={fold!r}: cv=group_kfold with cv.k={k} has folds 1..{k}")
        group = sorted(set(users))[int(fold) - 1::k]
        return [i for i, u in enumerate(users) if u in group], None, f"fold {fold} of {k} (users {', '.join(group)})"
    if fold not in fold_names(cv, users):
        raise DataError(f"cv.fold={fold!r} is not a fold of cv.dir={_dir(cv)} (its folds: "
                        f"{', '.join(fold_names(cv, users))})")
    base = _dir(cv)
    test = base / fold / "test.txt" if (base / fold / "test.txt").is_file() else base / f"{fold}_Out" / "itr_1" / \
        "Test.txt"
    val = base / fold / "val.txt"
    chosen = read_list(test, names, users)
    listed = read_list(val, names, users) if val.is_file() else None
    return chosen, listed, f"fold {fold} of {base} ({len(chosen)} test recordings)"


def read_list(path: Path, names: list[str], users: list[str]) -> list[int]:
    """The recordings a list file names (by recording or by user); a DataError naming the line of an entry that
    is neither."""
    index = {n: i for i, n in enumerate(names)}
    out = []
    for no, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        words = line.split()
        if not words or words[0].startswith("#"):
            continue
        entry = words[-1]
        for s in SUFFIXES:
            entry = entry.removesuffix(s)
        if entry in index:
            out.append(index[entry])
        elif entry in users:
            out += [i for i, u in enumerate(users) if u == entry]
        else:
            raise DataError(f"{path}:{no}: {entry!r} is neither a recording nor a user of this data (recordings "
                            f"such as {', '.join(names[:3])}; users {', '.join(sorted(set(users)))})")
    if not out:
        raise DataError(f"{path}: lists no recording")
    return sorted(set(out))


def _dir(cv: dict) -> Path:
    if not cv.get("dir"):
        raise DataError("cv=files needs cv.dir=<a folder of folds> (<fold>/test.txt, or JIGSAWS's "
                        "Experimental_setup/<Task>/unBalanced/GestureRecognition/UserOut)")
    base = Path(cv["dir"]).expanduser()
    if not base.is_dir():
        raise DataError(f"cv.dir={base}: no such folder")
    return base


def _k(cv: dict, users: list[str]) -> int:
    k, n = cv.get("k"), len(set(users))
    if isinstance(k, bool) or not isinstance(k, int) or not 2 <= k <= n:
        raise DataError(f"cv.k must be a whole number of folds from 2 to the {n} users, got {k!r}")
    return k
