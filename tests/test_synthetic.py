"""The synthetic JIGSAWS: layout, determinism, physical consistency."""

import numpy as np

from surgformer.data.jigsaws import load_task
from surgformer.data.synthetic import HZ, write_synthetic

SUTURING = {0, 1, 2, 3, 4, 5, 6, 8, 9, 10, 11}


def test_layout_is_read_by_the_same_reader(synthetic_root):
    data = load_task(synthetic_root, "Suturing", use_cache=False)  # parsed here, not read from the cache
    assert len(data.trials) == 40 and data.users == list("BCDEFGHI")
    assert not [i for i in data.issues if i.action != "note"] and not data.issues
    assert set(data.official_folds) == {t.name for t in data.trials}
    labels = np.concatenate([t.labels for t in data.trials])
    assert set(np.unique(labels)) <= SUTURING
    assert (labels == 0).mean() > 0.005  # unannotated G0 gaps exist
    assert all(t.labels[t.labels > 0][-1] == 11 for t in data.trials)  # each trial ends dropping the suture
    assert {t.skill for t in data.trials} == {"N", "I", "E"}


def test_deterministic_by_seed(tmp_path):
    a = write_synthetic(tmp_path / "a", seed=3, trials_per_user=1, max_seconds=5)
    b = write_synthetic(tmp_path / "b", seed=3, trials_per_user=1, max_seconds=5)
    c = write_synthetic(tmp_path / "c", seed=4, trials_per_user=1, max_seconds=5)
    files = sorted(p.relative_to(a) for p in a.rglob("*.txt"))
    assert files == sorted(p.relative_to(b) for p in b.rglob("*.txt"))
    assert all((a / f).read_bytes() == (b / f).read_bytes() for f in files)
    assert any((a / f).read_bytes() != (c / f).read_bytes() for f in files if (c / f).exists())


def test_physically_consistent(synthetic_root):
    trial = load_task(synthetic_root, "Suturing").trials[0]
    k = trial.kinematics.astype(np.float64)
    for c in range(0, 76, 19):  # each of the four manipulators
        pos, rot, vel = k[:, c:c + 3], k[:, c + 3:c + 12].reshape(-1, 3, 3), k[:, c + 12:c + 15]
        assert np.abs(pos).max() < 1.0  # metres, not millimetres
        np.testing.assert_allclose(vel, np.gradient(pos, 1 / HZ, axis=0), atol=2e-4)
        np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-5)
        np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-5)
        # angular velocity (body frame) integrates the rotation: R[t+1] ~ R[t] exp(w dt)
        w = k[1:, c + 15:c + 18]
        rel = rot[:-1].transpose(0, 2, 1) @ rot[1:]
        skew = np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0], rel[:, 1, 0] - rel[:, 0, 1]], 1) / 2
        np.testing.assert_allclose(skew * HZ, w, atol=0.02)


def test_users_differ_and_gestures_differ(synthetic_root):
    """Gesture-dependent motion and per-user style: mean tooltip speed differs between users, and the
    position a gesture goes to differs between gestures."""
    data = load_task(synthetic_root, "Suturing")
    speed = {u: np.mean([np.linalg.norm(t.kinematics[:, 12:15], axis=1).mean() for t in data.trials if t.user == u])
             for u in data.users}
    assert max(speed.values()) / min(speed.values()) > 1.2
    allk = np.concatenate([t.kinematics for t in data.trials])
    labels = np.concatenate([t.labels for t in data.trials])
    means = np.array([allk[labels == g, :3].mean(0) for g in (1, 2, 3, 6)])
    assert np.linalg.norm(means[:, None] - means[None], axis=-1)[np.triu_indices(4, 1)].min() > 0.003
