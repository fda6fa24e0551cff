"""Property-based: on random bytes and random row mutations the reader either loads or raises its own
DataError, never an unrelated exception, with the parse cache off and on (a cached result is read back the same);
and the vectorised parser agrees with the line-by-line one."""

import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from surgformer.data.channels import JIGSAWS
from surgformer.data.jigsaws import _load_kinematics_cached, _parse_slow, parse_transcription
from surgformer.data.schema import DataError

ROW = " ".join(f"{v:14.8f}" for v in np.linspace(-1, 1, 76))
GOOD = "\n".join([ROW] * 40) + "\n"
TOKENS = st.sampled_from(["nan", "inf", "-inf", "1e5", "abc", "", "1.2.3", "0x1", "\t", "1,5", "+", "-0.0", "\x00",
                          "1e", "é", "  ", "7", "NaN", "1e39", "-3.5e38", "1e308", "3.4e38"])
CACHE = st.booleans()


def _load_or_data_error(data: bytes, cache: bool = False):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "f.txt"
        path.write_bytes(data)
        results = []
        for _ in range(2 if cache else 1):  # with the cache: parsed and stored, then read back from the cache
            try:
                arr, issues = _load_kinematics_cached(path, Path(d) / "cache" if cache else None, 0.05)
            except DataError as e:
                assert str(e).startswith(str(path))
                return None
            assert arr.dtype == np.float32 and arr.shape[1] == 76 and np.isfinite(arr).all()
            assert all(isinstance(i.line, int) for i in issues if i.line is not None)
            results.append((arr, [(i.line, i.message, i.action) for i in issues]))
        if cache:
            np.testing.assert_array_equal(results[0][0], results[1][0])
            assert results[0][1] == results[1][1]
    return results[0][0], [type("I", (), {"line": line}) for line, _, _ in results[0][1]]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=3000), CACHE)
def test_random_bytes(data, cache):
    _load_or_data_error(data, cache)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 39), st.integers(0, 75), TOKENS), max_size=4), CACHE)
def test_random_row_mutations(mutations, cache):
    rows = [ROW.split() for _ in range(40)]
    for r, c, tok in mutations:
        rows[r][c] = tok
    text = "\n".join(" ".join(r) for r in rows) + "\n"
    result = _load_or_data_error(text.encode(), cache)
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
    with np.errstate(invalid="ignore"):  # rows the reader keeps: finite, within float32 and plausible
        ok = np.isfinite(slow).all(axis=1) & (np.abs(slow) <= np.minimum(np.finfo(np.float32).max,
                                                                         JIGSAWS.limits())).all(axis=1)
    np.testing.assert_array_equal(arr[ok], slow[ok].astype(np.float32))


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=300), st.integers(1, 500))
def test_random_transcriptions(text, n_frames):
    labels, issues = parse_transcription("t.txt", text, n_frames)
    assert labels.shape == (n_frames,) and labels.min() >= 0 and labels.max() < 16
    assert all(i.path == "t.txt" and i.line >= 1 for i in issues)


def test_fast_path_equals_numpy_loadtxt():
    from surgformer.data.jigsaws import parse_kinematics

    arr, issues = parse_kinematics("f.txt", GOOD.encode())
    assert not issues
    np.testing.assert_array_equal(arr, np.loadtxt(GOOD.splitlines()).astype(np.float32))
