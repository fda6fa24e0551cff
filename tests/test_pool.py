"""Pooled training across tasks (data.pool): who trains, what normalises, fine-tuning, the task indicator and
outputs limited to the target task's gestures, end to end through a checkpoint and a stream."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import surgformer.run as training
from surgformer.config import data_fingerprint
from surgformer.data.datamodule import TrialDataModule, WindowDataModule
from surgformer.data.schema import DataError
from surgformer.data.synthetic import write_synthetic
from surgformer.data.windows import WindowSpec
from surgformer.errors import ConfigError
from tests.conftest import compose_cfg

SMALL = dict(trials_per_user=2, max_seconds=12)


@pytest.fixture(scope="module")
def pooled_root(tmp_path_factory):
    """Suturing and a 'Knot_Tying' with the same kinematics whose G5 is relabelled G12: a gesture the target task
    (Suturing) never shows, so a pooled model learns to name it on Suturing-like motion."""
    root = tmp_path_factory.mktemp("pooled")
    write_synthetic(root, seed=0, task="Suturing", **SMALL)
    write_synthetic(root, seed=0, task="Knot_Tying", **SMALL)
    for f in (root / "Knot_Tying" / "transcriptions").glob("*.txt"):
        f.write_text(f.read_text().replace(" G5 ", " G12 "))
    return root


def _dm(cls, root, fold="B", **kw):
    spec = WindowSpec(1, 5, 5)
    dm = cls(spec, root=str(root), task="Suturing", source="jigsaws", hz=5, arm="psm", use_cache=False,
             cv={"name": "louo", "fold": fold, "val_frac": 0.1}, **kw)
    dm.setup()
    return dm


@pytest.mark.parametrize("cls", [TrialDataModule, WindowDataModule])
def test_the_test_users_trials_of_every_task_stay_out_and_validation_is_the_targets(pooled_root, cls):
    dm = _dm(cls, pooled_root, fold="C", pool=["Knot_Tying"])
    names = dm.seqs.names
    t = dm.trial_split
    train = {names[i] for i in t.train + t.pool}
    assert not any(n.endswith(("_C001", "_C002")) for n in train)  # the test user, in either task
    assert {n for n in train if n.startswith("Knot_Tying")} == {f"Knot_Tying_{u}00{k}" for u in "BDEFGHI"
                                                                 for k in (1, 2)}
    assert all(names[i].startswith("Suturing") for i in t.val + t.test)
    assert {names[i] for i in t.test} == {"Suturing_C001", "Suturing_C002"}
    # the windows the model trains on are exactly those trials'
    trained = np.unique(dm.seqs.trial_of(np.asarray(dm.sets["train"].starts if cls is WindowDataModule else
                                                    [dm.seqs.offsets[i] for i in dm.sets["train"].trials])))
    assert {names[i] for i in trained} == train
    assert dm.pool_record == {"tasks": {"Suturing": len(t.train), "Knot_Tying": 14}, "mode": "joint",
                              "finetune_frac": None, "task_input": False}
    assert "pooled: Knot_Tying 14 trials, joint" in dm.description


def test_normalisation_sees_the_training_trials_of_every_task_and_nothing_else(pooled_root):
    dm = _dm(TrialDataModule, pooled_root, fold="B", pool=["Knot_Tying"], task_input=True)
    s, t = dm.seqs, dm.trial_split
    rows = np.concatenate([np.arange(s.offsets[i], s.offsets[i + 1]) for i in t.train + t.pool])
    np.testing.assert_allclose(dm.feat_norm.mean, s.feats[rows].mean(0), atol=1e-5)
    everything = s.feats.mean(0)  # the test and validation trials would move it
    assert not np.allclose(dm.feat_norm.mean[:38], everything[:38], atol=1e-5)
    # the task indicator: one column per task after the 38 kinematics columns, the target's first
    assert s.feats.shape[1] == 40
    for i, name in enumerate(s.names):
        code = s.feats[s.offsets[i]: s.offsets[i + 1], 38:]
        assert (code == ([1, 0] if name.startswith("Suturing") else [0, 1])).all()


def test_one_task_is_todays_split_and_inputs(pooled_root):
    pooled, alone = _dm(TrialDataModule, pooled_root, pool=["Knot_Tying"]), _dm(TrialDataModule, pooled_root,
                                                                                 task_input=True)
    assert (pooled.trial_split.train, pooled.trial_split.val, pooled.trial_split.test) == (
        alone.trial_split.train, alone.trial_split.val, alone.trial_split.test)
    assert alone.seqs.feats.shape[1] == 38 and alone.pool_record is None and alone.allowed_classes is None
    assert alone.description == alone.trial_split.description and "pooled" not in alone.description


def test_finetune_trains_the_last_epochs_on_the_target_alone(pooled_root):
    dm = _dm(TrialDataModule, pooled_root, pool=["Knot_Tying"], pool_mode="finetune", finetune_frac=0.3)
    assert dm.reload_each_epoch
    seen = []
    for epoch in range(10):
        dm.trainer = SimpleNamespace(max_epochs=10, current_epoch=epoch)
        seen.append(len(dm.train_dataloader().dataset))
    n_target, n_all = len(dm.trial_split.train), len(dm.trial_split.train) + len(dm.trial_split.pool)
    assert seen == [n_all] * 7 + [n_target] * 3
    assert not _dm(TrialDataModule, pooled_root, pool=["Knot_Tying"]).reload_each_epoch


def test_pool_errors_name_the_key(pooled_root):
    with pytest.raises(DataError, match="none the target task"):
        _dm(TrialDataModule, pooled_root, pool=["Suturing"])
    with pytest.raises(DataError, match="pool_mode must be one of joint, finetune"):
        _dm(TrialDataModule, pooled_root, pool=["Knot_Tying"], pool_mode="both")
    with pytest.raises(DataError, match="Needle_Passing"):  # a task folder that is not there
        _dm(TrialDataModule, pooled_root, pool=["Needle_Passing"])
    spec = WindowSpec(1, 5, 5)
    dm = WindowDataModule(spec, root=str(pooled_root), task="Suturing", source="jigsaws", hz=5, use_cache=False,
                          cv={"name": "holdout"}, pool=["Knot_Tying"])
    with pytest.raises(DataError, match="cv=holdout"):
        dm.setup()


def test_the_data_fingerprint_covers_the_pooled_tasks(pooled_root):
    base = {"source": "jigsaws", "root": str(pooled_root), "task": "Suturing"}
    alone, pooled = data_fingerprint(base), data_fingerprint({**base, "pool": ["Knot_Tying"]})
    assert alone != pooled
    f = pooled_root / "Knot_Tying" / "transcriptions" / "Knot_Tying_B001.txt"
    f.write_text(f.read_text() + "\n")
    assert data_fingerprint({**base, "pool": ["Knot_Tying"]}) != pooled and data_fingerprint(base) == alone


@pytest.mark.slow
def test_a_pooled_checkpoint_names_only_target_gestures_and_streams_as_offline(pooled_root, tmp_path):
    from surgformer.checkpoints import load_run
    from surgformer.stream import Streamer

    cfg = compose_cfg("data=jigsaws", f"data.root={pooled_root}", "data.task=Suturing", "data.arm=psm",
                      "data.pool=[Knot_Tying]", "data.task_input=true", "data.pool_mode=finetune",
                      "trainer.max_epochs=4", "trainer.enable_progress_bar=false", "model.stages=1",
                      "model.layers=3", output_dir=tmp_path)
    training.train(cfg)
    rec = json.loads((tmp_path / "metrics.json").read_text())
    assert rec["pool"]["tasks"]["Knot_Tying"] == 14 and rec["pool"]["mode"] == "finetune"
    assert rec["pool"]["task_input"] is True and "pooled: Knot_Tying 14 trials" in rec["split"]

    module, _, dm = load_run(tmp_path)
    assert module.n_feat == module.inputs.width + 2  # the kinematics columns and one per task
    allowed = set(dm.allowed_classes.tolist())
    assert 12 not in allowed and 5 in allowed
    assert (module.class_bias[sorted(allowed)] == 0).all() and module.class_bias[12] < -1e3
    i = dm.trial_split.test[0]
    batch = dm.test_dataloader().dataset.__getitems__([0])
    assert int(batch["trial"][0]) == i
    with torch.no_grad():
        raw = module.net(batch["k"], batch["mask"])[-1][0]
    offline = module.restrict(raw).softmax(-1)
    assert raw.softmax(-1)[:, 12].max() > 1e-3 and offline[:, 12].max() < 1e-12  # G12: learnt, never given
    assert set(offline.argmax(-1).tolist()) <= allowed

    s = Streamer.from_checkpoint(tmp_path / "checkpoints" / "best.ckpt" if rec["tested_checkpoint"] == "best"
                                 else tmp_path / "checkpoints" / "last.ckpt")
    kin = dm.data.trials[i].kinematics
    outs = [s.step(f) for f in kin]
    online = torch.from_numpy(np.stack([o["probs"] for o in outs[:: module.rate_step]]))
    torch.testing.assert_close(online, offline[: len(online)], atol=1e-5, rtol=0)


def test_pool_composes_and_sizes_the_inputs():
    cfg = compose_cfg("data.pool=[Knot_Tying,Needle_Passing]", "data.task_input=true")
    assert cfg.task.d_enc == 14 + 3  # DiPietro's 14 kinematics columns + 3 tasks
    assert compose_cfg("data.pool=[Knot_Tying]").task.d_enc == 14  # no indicator asked for
    with pytest.raises(ConfigError, match="data.pool_mode"):
        from surgformer.config import check_types

        check_types(compose_cfg("data.pool_mode=both"))


@pytest.mark.parametrize("task,options", [("gesture_recog", {"decoder": "autoregressive"}),
                                          ("gesture_recog", {"decoder": "autoregressive", "beam": 3}),
                                          ("gesture_recog", {"decoder": "parallel"}), ("gesture_pred", {})])
def test_window_models_name_only_the_allowed_gestures(task, options):
    from surgformer.regimes import make_module

    torch.manual_seed(0)
    m = make_module(task, hz=10, arm="psm", **options).eval()
    k = torch.randn(8, m.spec.obs, m.n_feat)
    if task == "gesture_recog":
        labels = lambda: m.predict(k, m.start_vector(len(k)))[0]  # noqa: E731
    else:
        g = torch.randint(0, 16, (8, m.spec.obs))
        labels = lambda: m.forward_batch({"k": k, "g_obs": g}).argmax(-1)  # noqa: E731
    before = set(labels().flatten().tolist())
    allowed = sorted(set(range(16)) - before)[:2]  # gestures it did not name: now the only ones it may
    m.class_bias.fill_(-1e4)
    m.class_bias[allowed] = 0.0
    assert set(labels().flatten().tolist()) <= set(allowed)


def test_a_pooled_tasks_defects_are_reported_with_the_targets(tmp_path):
    for task in ("Suturing", "Knot_Tying"):
        write_synthetic(tmp_path, seed=0, task=task, users="BCD", trials_per_user=1, max_seconds=8)
    f = tmp_path / "Knot_Tying" / "kinematics" / "AllGestures" / "Knot_Tying_C001.txt"
    lines = f.read_text().splitlines()
    lines[10] = "x " * 76
    f.write_text("\n".join(lines) + "\n")
    dm = _dm(TrialDataModule, tmp_path, pool=["Knot_Tying"])
    assert any("Knot_Tying_C001.txt" in i.path and i.line == 11 for i in dm.data.issues)
