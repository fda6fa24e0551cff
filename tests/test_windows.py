"""Windows, splits and normalisation: exactly the windows of docs/design.md, and no leak from test users into
training."""

import numpy as np
import pytest
import torch

from surgformer.data.channels import Inputs
from surgformer.data.datamodule import WindowDataModule
from surgformer.data.jigsaws import load_task
from surgformer.data.schema import DataError
from surgformer.data.windows import Sequences, WindowSpec, holdout_split, leave_out_split, louo_split, samples


@pytest.fixture(scope="module")
def data(synthetic_root):
    return load_task(synthetic_root, "Suturing")


def test_downsampling_keeps_every_third_frame(data):
    s10, s30 = (Sequences.from_trials(data.trials, Inputs(arm="mtm"), hz) for hz in (10, 30))
    t0 = data.trials[0]
    np.testing.assert_array_equal(s10.feats[: s10.offsets[1]], t0.kinematics[::3, :38])
    np.testing.assert_array_equal(s10.labels[: s10.offsets[1]], t0.labels[::3])
    assert s30.offsets[-1] == sum(len(t) for t in data.trials)
    with pytest.raises(DataError, match="must divide"):
        Sequences.from_trials(data.trials, Inputs(arm="mtm"), 7)
    with pytest.raises(DataError, match="whole, positive number"):
        samples(1.05, 10)


def test_windows_never_cross_trials(data):
    seqs = Sequences.from_trials(data.trials, Inputs(arm="psm"), 10)
    spec = WindowSpec(0, 10, 10)
    starts = seqs.starts(spec.span)
    assert (seqs.trial_of(starts) == seqs.trial_of(starts + spec.span - 1)).all()
    per_trial = np.diff(seqs.offsets) - spec.span + 1
    assert len(starts) == per_trial.sum()


def _dm(spec, **cv):
    dm = WindowDataModule(spec, root=None, task="Suturing", arm="mtm", hz=spec.obs, cv=cv, seed=1)
    dm.setup()
    return dm


def test_recognition_window_content(synthetic_root):
    dm = _dm(WindowSpec(1, 30, 0), name="louo", fold="B", val_frac=0.0)
    b = dm.sets["test"].__getitems__([0, 7])
    s = dm.split.test[7]
    labels = dm.seqs.labels
    assert b["g_prev"][1] == labels[s] and torch.equal(b["g_obs"][1], torch.from_numpy(labels[s + 1: s + 31]))
    np.testing.assert_allclose(b["k"][1].numpy(), dm.feat_norm(dm.seqs.feats[s + 1: s + 31]), atol=1e-6)
    assert b["g_fut"].shape == (2, 0)


def test_louo_has_no_leak(synthetic_root):
    spec = WindowSpec(0, 10, 10)
    dm = _dm(spec, name="louo", fold="D", val_frac=0.2)
    seqs = dm.seqs
    users = np.array(seqs.users)
    for part in ("train", "val"):
        trials = seqs.trial_of(getattr(dm.split, part))
        assert "D" not in set(users[trials]), part
    assert set(users[seqs.trial_of(dm.split.test)]) == {"D"}
    assert not set(seqs.trial_of(dm.split.val)) & set(seqs.trial_of(dm.split.train))
    # the statistics are those of the training trials' frames, and do not move when test data changes
    train_trials = sorted(set(seqs.trial_of(dm.split.train)))
    frames = np.concatenate([np.arange(seqs.offsets[i], seqs.offsets[i + 1]) for i in train_trials])
    np.testing.assert_allclose(dm.feat_norm.mean, seqs.feats[frames].mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(dm.pos_norm.std, seqs.pos[frames].std(0), rtol=1e-4)
    test_frames = dm.split_frames("test")
    seqs.feats[test_frames] += 1000.0
    seqs.pos[test_frames] *= 3
    split = louo_split(seqs, spec, "D", 0.2, 1)
    assert np.array_equal(split.train, dm.split.train)
    from surgformer.data.windows import Normalizer

    again = Normalizer.fit(seqs.feats[seqs.covered(split.train, spec.span)])
    np.testing.assert_array_equal(again.mean, dm.feat_norm.mean)


def test_unknown_fold_is_an_error(data):
    seqs = Sequences.from_trials(data.trials, Inputs(arm="mtm"), 10)
    with pytest.raises(DataError, match=r"cv.fold='Z'.*users present: \['B'"):
        louo_split(seqs, WindowSpec(0, 10, 10), "Z", 0.1, 0)


def test_loso_tests_one_trial_number_of_every_user_and_trains_on_the_others(data):
    seqs = Sequences.from_trials(data.trials, Inputs(arm="mtm"), 10)
    spec = WindowSpec(0, 10, 10)
    split = leave_out_split(seqs, spec, "trial", "2", 0.2, 0)
    numbers, users = np.array(seqs.numbers), np.array(seqs.users)
    test = set(seqs.trial_of(split.test))
    assert test == {i for i, n in enumerate(seqs.numbers) if n == 2}
    assert set(users[list(test)]) == set(seqs.users)  # every surgeon is in the test (and in training)
    assert set(users[seqs.trial_of(split.train)]) == set(seqs.users)
    for part in (split.train, split.val):
        assert 2 not in set(numbers[seqs.trial_of(part)])
    assert len(split.val) and not set(seqs.trial_of(split.val)) & set(seqs.trial_of(split.train))
    assert "LOSO: test trial 2" in split.description
    with pytest.raises(DataError, match=r"cv.fold='9' is not a trial number.*present: \['1', '2'"):
        leave_out_split(seqs, spec, "trial", "9", 0.1, 0)


def test_holdout_is_the_papers_shuffled_70_30(data):
    seqs = Sequences.from_trials(data.trials, Inputs(arm="mtm"), 10)
    spec = WindowSpec(0, 10, 10)
    split = holdout_split(seqs, spec, 0.7, 0.1, 0)
    n = len(seqs.starts(spec.span))
    assert len(split.train) + len(split.val) + len(split.test) == n
    assert abs(len(split.test) / n - 0.3) < 0.01
    assert not set(split.train) & set(split.test) and not set(split.val) & set(split.test)
    assert "optimistic" in split.description
    # shuffled over all trials: the test windows come from (almost) every trial
    assert len(set(seqs.trial_of(split.test))) == len(seqs.names)


def test_the_window_and_sequence_index_helpers():
    from surgformer.data.windows import Sequences, WindowSpec

    s = WindowSpec(past=1, obs=3, pred=2)
    assert s.lead == 3 and s.last_observed(np.array([0, 5])).tolist() == [3, 8]
    assert s.ends(8).tolist() == [3, 4, 5]  # windows of 6 samples in 8: starting at 0, 1, 2
    known = np.array([1, 1, 1, 0, 1, 1, 1, 1], dtype=bool)
    assert s.fully_known(known).tolist() == [False, False, True, False, False, False, True, True]
    seqs = Sequences(np.zeros((7, 1)), np.zeros((7, 6)), np.arange(7), np.array([0, 3, 7]), ["a", "b"], ["B", "C"],
                     [1, 1])
    assert seqs.labels[seqs.rows(1)].tolist() == [3, 4, 5, 6] and seqs.length(0) == 3
