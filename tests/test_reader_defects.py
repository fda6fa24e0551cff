"""Corrupt copies of real (or, where ../shared is absent, synthetic) files in each documented way: each defect
gets a message naming the file and line, and the rest of the task still loads."""

import os

import numpy as np
import pytest

from surgformer.data.jigsaws import load_task
from surgformer.data.schema import DataError


def _load(root, task):
    return load_task(root, task, use_cache=False)


def _lines(path):
    return path.read_text().splitlines()


def _issues(data, needle):
    return [str(i) for i in data.issues if needle in str(i)]


def _kin(root, task, name):
    return root / task / "kinematics" / "AllGestures" / f"{name}.txt"


def _tr(root, task, name):
    return root / task / "transcriptions" / f"{name}.txt"


def test_clean_copy_loads(task_copy):
    root, task, names = task_copy
    data = _load(root, task)
    assert [t.name for t in data.trials] == names
    assert not [i for i in data.issues if i.action != "note"]


def test_empty_kinematics(task_copy):
    root, task, names = task_copy
    _kin(root, task, names[0]).write_bytes(b"")
    data = _load(root, task)
    assert [t.name for t in data.trials] == names[1:]
    (msg,) = _issues(data, f"{names[0]}.txt")
    assert "empty kinematics file" in msg and "[skipped]" in msg


def test_kinematics_without_transcription(task_copy):
    root, task, names = task_copy
    _tr(root, task, names[1]).unlink()
    data = _load(root, task)
    assert [t.name for t in data.unlabelled] == [names[1]] and len(data.trials) == 2
    assert _issues(data, "no transcription")


def test_transcription_without_kinematics(task_copy):
    root, task, names = task_copy
    _kin(root, task, names[2]).unlink()
    data = _load(root, task)
    assert len(data.trials) == 2
    assert any(f"transcriptions/{names[2]}.txt" in m and "no kinematics" in m for m in _issues(data, names[2]))


def test_segment_beyond_last_frame_is_clipped(task_copy):
    root, task, names = task_copy
    n = len(_lines(_kin(root, task, names[0])))
    lines = _lines(_tr(root, task, names[0]))
    start = lines[-1].split()[0]
    lines[-1] = f"{start} {n + 50} G11"
    _tr(root, task, names[0]).write_text("\n".join(lines) + "\n")
    data = _load(root, task)
    (msg,) = _issues(data, "ends past")
    assert f"{names[0]}.txt:{len(lines)}:" in msg and f"last frame {n}" in msg
    trial = next(t for t in data.trials if t.name == names[0])
    assert trial.labels[-1] == 11 and len(trial.labels) == n


def test_overlapping_segments_keep_earlier_label(task_copy):
    root, task, names = task_copy
    path = _tr(root, task, names[0])
    lines = _lines(path)
    s0, e0, g0 = lines[0].split()
    s1, e1, g1 = lines[1].split()
    lines[1] = f"{int(e0) - 4} {e1} {g1}"  # starts 5 frames inside the first segment
    path.write_text("\n".join(lines) + "\n")
    data = _load(root, task)
    (msg,) = _issues(data, "overlaps")
    assert f"{names[0]}.txt:2:" in msg and "overlaps line 1 on 5 frames" in msg
    labels = next(t for t in data.trials if t.name == names[0]).labels
    assert labels[int(e0) - 1] == int(g0[1:]) and labels[int(e0)] == int(g1[1:])


def test_reversed_and_malformed_and_unknown_lines_are_skipped(task_copy):
    root, task, names = task_copy
    path = _tr(root, task, names[0])
    lines = _lines(path) + ["900 800 G3", "10 20", "30 40 G21", "a b G2"]
    path.write_text("\n".join(lines) + "\n")
    data = _load(root, task)
    n = len(lines)
    assert any(f":{n - 3}:" in m and "reversed segment 900 > 800" in m for m in _issues(data, names[0]))
    assert any(f":{n - 2}:" in m and "expected 'start end G<k>'" in m for m in _issues(data, names[0]))
    assert any(f":{n - 1}:" in m and "unknown gesture id G21" in m for m in _issues(data, names[0]))
    assert any(f":{n}:" in m and "expected 'start end G<k>'" in m for m in _issues(data, names[0]))
    assert len(data.trials) == 3


def _corrupt_row(path, row, fn):
    lines = _lines(path)
    lines[row] = fn(lines[row])
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("fault, expected", [
    (lambda line: " ".join(line.split()[:75]), "expected 76 numbers, found 75"),
    (lambda line: line + " 1.0", "expected 76 numbers, found 77"),
    (lambda line: line.replace(line.split()[4], "abc", 1), "column 5: 'abc' is not a number"),
    (lambda line: line.replace(line.split()[0], "nan", 1), "non-finite value"),
    (lambda line: line.replace(line.split()[0], "-inf", 1), "non-finite value"),
])
def test_bad_rows_are_named_and_repaired(task_copy, fault, expected):
    root, task, names = task_copy
    path = _kin(root, task, names[1])
    before = np.loadtxt(path)
    _corrupt_row(path, 9, fault)
    data = _load(root, task)
    (msg,) = _issues(data, f"{names[1]}.txt:10:")
    assert expected in msg and "interpolation" in msg and "[repaired]" in msg
    kin = next(t for t in data.trials if t.name == names[1]).kinematics
    assert len(kin) == len(before) and np.isfinite(kin).all()
    np.testing.assert_allclose(kin[9], (before[8] + before[10]) / 2, atol=1e-5)  # interpolated
    np.testing.assert_allclose(kin[11:], before[11:], atol=1e-6)  # the rest untouched


def test_too_many_bad_rows_skips_only_that_trial(task_copy):
    root, task, names = task_copy
    path = _kin(root, task, names[0])
    lines = _lines(path)
    path.write_text("\n".join(["x" + row if i % 5 == 0 else row for i, row in enumerate(lines)]) + "\n")
    data = _load(root, task)
    assert [t.name for t in data.trials] == names[1:]
    (msg,) = _issues(data, "unusable")
    assert f"{names[0]}.txt" in msg and "more than 5%" in msg


def test_not_a_jigsaws_root(tmp_path):
    (tmp_path / "something").mkdir()
    with pytest.raises(DataError) as e:
        load_task(tmp_path, "Suturing")
    assert "is not a JIGSAWS layout" in str(e.value) and "kinematics/AllGestures" in str(e.value)
    assert "something" in str(e.value)


def test_no_usable_trial_is_an_error(task_copy):
    root, task, names = task_copy
    for n in names:
        _kin(root, task, n).write_bytes(b"")
    with pytest.raises(DataError, match="no usable labelled trial") as e:
        _load(root, task)
    assert all(n in str(e.value) for n in names)


def test_bad_meta_line(task_copy):
    root, task, names = task_copy
    (root / task / f"meta_file_{task}.txt").write_text(f"{names[0]}\t\tE\t20\t\t1\t2\t3\t4\t5\t6\ngarbage\n")
    data = _load(root, task)
    assert data.trials[0].skill == "E" and data.trials[0].grs == 20 and data.trials[1].skill is None
    assert _issues(data, f"meta_file_{task}.txt:2:")


def test_data_folder_is_never_written(task_copy, tmp_path_factory):
    root, task, _ = task_copy
    before = {p: p.stat().st_mtime_ns for p in root.rglob("*")}
    load_task(root, task, cache_dir=tmp_path_factory.mktemp("c"))
    assert {p: p.stat().st_mtime_ns for p in root.rglob("*")} == before


def test_cache_serves_parsed_files_and_never_stale(task_copy, tmp_path_factory, monkeypatch):
    root, task, names = task_copy
    cache = tmp_path_factory.mktemp("cache")
    first = load_task(root, task, cache_dir=cache)
    import surgformer.data.jigsaws as jig

    calls = []
    real = jig.parse_kinematics
    monkeypatch.setattr(jig, "parse_kinematics", lambda *a, **k: calls.append(a[0]) or real(*a, **k))
    second = load_task(root, task, cache_dir=cache)
    assert calls == []  # all from the cache
    assert all(np.array_equal(a.kinematics, b.kinematics) for a, b in zip(first.trials, second.trials))
    # edit one value keeping size and mtime: the content key still sees it
    path = _kin(root, task, names[0])
    st = path.stat()
    text = path.read_text()
    first_value = text.split()[0]
    edited = text.replace(first_value, first_value[:-1] + ("1" if first_value[-1] != "1" else "2"), 1)
    path.write_text(edited)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    third = load_task(root, task, cache_dir=cache)
    assert calls == [str(path)]
    assert third.trials[0].kinematics[0, 0] != first.trials[0].kinematics[0, 0]
