"""Property-based: on random bytes and random row mutations the reader either loads or raises its own
DataError, never an unrelated exception; and the vectorised parser agrees with the line-by-line one."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from surgformer.data.jigsaws import DataError, _parse_slow, parse_kinematics, parse_transcription

ROW = " ".join(f"{v:14.8f}" for v in np.linspace(-1, 1, 76))
GOOD = "\n".join([ROW] * 40) + "\n"
TOKENS = st.sampled_from(["nan", "inf", "-inf", "1e5", "abc", "", "1.2.3", "0x1", "\t", "1,5", "+", "-0.0", "\x00",
                          "1e", "é", "  ", "7"])


def _load_or_data_error(data: bytes):
    try:
        arr, issues = parse_kinematics("f.txt", data)
    except DataError as e:
        assert str(e).startswith("f.txt")
        return None
    assert arr.dtype == np.float32 and arr.shape[1] == 76 and np.isfinite(arr).all()
    return arr, issues


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=3000))
def test_random_bytes(data):
    _load_or_data_error(data)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 39), st.integers(0, 75), TOKENS), max_size=4))
def test_random_row_mutations(mutations):
    rows = [ROW.split() for _ in range(40)]
    for r, c, tok in mutations:
        rows[r][c] = tok
    text = "\n".join(" ".join(r) for r in rows) + "\n"
    result = _load_or_data_error(text.encode())
    if result is None:
        return
    arr, issues = result
    touched = {r for r, _, _ in mutations}
    # untouched rows are exactly the clean values
    clean = np.array(ROW.split(), dtype=np.float64).astype(np.float32)
    for r in set(range(40)) - touched:
        if not any(i.line == r + 1 for i in issues):
            np.testing.assert_array_equal(arr[r], clean)
    # whatever the fast path accepted, the slow path reads the same numbers
    slow, _ = _parse_slow("f.txt", text.encode().split(b"\n")[:40])
    ok = np.isfinite(slow).all(axis=1)
    np.testing.assert_array_equal(arr[ok], slow[ok].astype(np.float32))


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=300), st.integers(1, 500))
def test_random_transcriptions(text, n_frames):
    labels, issues = parse_transcription("t.txt", text, n_frames)
    assert labels.shape == (n_frames,) and labels.min() >= 0 and labels.max() < 16
    assert all(i.path == "t.txt" and i.line >= 1 for i in issues)


def test_fast_path_equals_numpy_loadtxt():
    arr, issues = parse_kinematics("f.txt", GOOD.encode())
    assert not issues
    np.testing.assert_array_equal(arr, np.loadtxt(GOOD.splitlines()).astype(np.float32))
