"""The reader on the real, partial JIGSAWS copy in ../shared (skipped where absent)."""

import numpy as np
import pytest

from surgformer.data.channels import Inputs
from surgformer.data.jigsaws import load_task
from surgformer.data.windows import Sequences, WindowDataset, WindowSpec, louo_split, rate_step
from surgformer.tasks import TASKS


def _messages(data):
    return [str(i) for i in data.issues]


@pytest.fixture(scope="module")
def knot(shared_root):
    return load_task(shared_root, "Knot_Tying")


@pytest.fixture(scope="module")
def needle(shared_root):
    return load_task(shared_root, "Needle_Passing")


def test_usable_trials(knot, needle):
    assert len(knot.trials) == 35 and knot.users == list("BCDEFGHI")
    assert len(needle.trials) == 20 and needle.users == list("BCDEFHI")
    for t in knot.trials + needle.trials:
        assert t.kinematics.shape[1] == 76 and t.kinematics.dtype == np.float32
        assert len(t.labels) == len(t) and t.labels.max() < 16 and t.skill in ("N", "I", "E")


def test_every_documented_defect_is_reported(knot, needle):
    k = _messages(knot)
    assert any("Knot_Tying_H002.txt" in m and "empty kinematics file" in m and "[skipped]" in m for m in k)
    for name in ("Knot_Tying_H001", "Knot_Tying_I004"):
        assert any(f"{name}.txt" in m and "no transcription" in m for m in k)
    assert any("transcriptions/Knot_Tying_G004.txt" in m and "no kinematics" in m for m in k)
    n = _messages(needle)
    for name in ("B005", "F002", "F005", "G002", "H003"):
        assert any(f"Needle_Passing_{name}.txt" in m and "no transcription" in m for m in n), name
    for name in ("C001", "C002", "C003", "D001", "H002", "H004", "I003", "I004"):
        assert any(f"transcriptions/Needle_Passing_{name}.txt" in m and "no kinematics" in m for m in n), name
    assert sorted(t.name for t in knot.unlabelled) == ["Knot_Tying_H001", "Knot_Tying_I004"]


def test_louo_folds_match_official_userout_files(knot, needle):
    for data in (knot, needle):
        assert not [m for m in _messages(data) if "mixes users" in m]
        # every usable trial sits in exactly the official fold of its own user
        assert set(data.official_folds) == {t.name for t in data.trials}
        assert all(data.official_folds[t.name] == t.user for t in data.trials)
    # listed trials that are absent on disk are reported
    assert any("lists Knot_Tying_G004" in m for m in _messages(knot))
    assert any("lists Needle_Passing_C001" in m for m in _messages(needle))


@pytest.mark.parametrize("task", sorted(TASKS))
@pytest.mark.parametrize("hz", [30, 10])
def test_window_counts_and_shapes(knot, task, hz):
    spec = TASKS[task].window(hz, 1.0, 1.0)
    assert spec == WindowSpec(1 if task == "gesture_recog" else 0, hz, 0 if task == "gesture_recog" else hz)
    seqs = Sequences.from_trials(knot.trials, Inputs(arm="psm"), hz)
    expected = sum(max(0, -(-len(t) // rate_step(hz)) - spec.span + 1) for t in knot.trials)
    assert len(seqs.starts(spec.span)) == expected
    split = louo_split(seqs, spec, "C", 0.0, 0)
    assert len(split.train) + len(split.test) == expected
    torch_arrays = [__import__("torch").from_numpy(a) for a in (seqs.feats, seqs.pos, seqs.labels)]
    ds = WindowDataset(*torch_arrays, seqs, split.test, spec)
    b = ds.__getitems__(list(range(5)))
    assert b["k"].shape == (5, spec.obs, 38) and b["g_obs"].shape == (5, spec.obs)
    assert b["p_fut"].shape == (5, spec.pred, 6) and b["g_fut"].shape == (5, spec.pred)


def test_positions_are_the_chosen_arms_tooltips_in_mm(knot):
    t = knot.trials[0]
    psm, mtm = (Sequences.from_trials([t], Inputs(arm=a), 30) for a in ("psm", "mtm"))
    np.testing.assert_allclose(psm.pos[:, :3], t.kinematics[:, 38:41] * 1000, rtol=1e-6)
    np.testing.assert_allclose(mtm.pos[:, 3:], t.kinematics[:, 19:22] * 1000, rtol=1e-6)
    assert psm.feats.shape[1] == 38 and np.array_equal(mtm.feats, t.kinematics[:, :38])
