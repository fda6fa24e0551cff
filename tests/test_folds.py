"""Folds as a dataset defines them (cv=files, the plain layout and JIGSAWS's) and K folds over users
(cv=group_kfold): each user on one side, listed validation trials used, bad lists named, sweeps over the folds."""

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from surgformer.data.datamodule import WindowDataModule
from surgformer.data.schema import DataError
from surgformer.data.windows import WindowSpec
from surgformer.errors import ConfigError
from tests.conftest import CONF

SPEC = WindowSpec(0, 10, 10)


def _dm(**cv):
    dm = WindowDataModule(SPEC, root=None, task="Suturing", arm="mtm", hz=10, cv=cv, seed=1)
    dm.setup()
    return dm


def _users(dm, part):
    return {dm.seqs.users[i] for i in getattr(dm.trial_split, part)}


def test_group_kfold_tests_every_user_once_and_never_on_both_sides(synthetic_root):
    seen = []
    for fold in (1, 2, 3):
        dm = _dm(name="group_kfold", k=3, fold=fold, val_frac=0.2)
        test = _users(dm, "test")
        assert not test & (_users(dm, "train") | _users(dm, "val"))
        assert all(dm.seqs.users[i] in test for i in range(len(dm.seqs.names))
                   if i not in dm.trial_split.train + dm.trial_split.val)  # a test user's trials are all tested
        seen += sorted(test)
    users = sorted(set(_dm(name="louo", fold="B", val_frac=0.0).seqs.users))
    assert sorted(seen) == users and len(seen) == len(set(seen))
    assert sorted(seen[:3]) == users[0::3]  # round robin over the sorted users
    with pytest.raises(DataError, match="cv.k must be a whole number of folds from 2"):
        _dm(name="group_kfold", k=1, fold=1)


def test_fold_lists_name_recordings_or_users_and_their_validation_trials(synthetic_root, tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "test.txt").write_text("Suturing_B001.txt\n\n# a whole user:\nC\n")
    (tmp_path / "a" / "val.txt").write_text("Suturing_D002\n")
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "test.txt").write_text("E\n")
    dm = _dm(name="files", dir=str(tmp_path), fold="a", val_frac=0.1)
    names = dm.seqs.names
    test = {names[i] for i in dm.trial_split.test}
    assert "Suturing_B001" in test and {n for n in names if "_C0" in n} <= test and len(test) == 1 + 5
    assert [names[i] for i in dm.trial_split.val] == ["Suturing_D002"]
    assert not {"B", "C"} & _users(dm, "train")  # B's other trials are neither trained on nor validated
    assert "Suturing_B001" in dm.description and "fold a" in dm.description
    (tmp_path / "b" / "test.txt").write_text("E\nSuturing_Z001\n")
    with pytest.raises(DataError, match=r"b/test.txt:2: 'Suturing_Z001' is neither a recording nor a user"):
        _dm(name="files", dir=str(tmp_path), fold="b")
    with pytest.raises(DataError, match="is not a fold of"):
        _dm(name="files", dir=str(tmp_path), fold="c")
    with pytest.raises(DataError, match="cv=files needs cv.dir"):
        _dm(name="files", fold="a")


def test_jigsaws_experimental_setup_lists_are_the_louo_folds(shared_root):
    base = shared_root / "Experimental_setup" / "Knot_Tying" / "unBalanced" / "GestureRecognition" / "UserOut"
    kw = dict(root=str(shared_root), task="Knot_Tying", source="jigsaws", arm="psm", hz=10, seed=1)
    listed = WindowDataModule(SPEC, cv={"name": "files", "dir": str(base), "fold": "1", "val_frac": 0.1}, **kw)
    louo = WindowDataModule(SPEC, cv={"name": "louo", "fold": "B", "val_frac": 0.1}, **kw)
    listed.setup()
    louo.setup()
    assert listed.trial_split.test == louo.trial_split.test and _users(listed, "test") == {"B"}


def test_sweep_folds_sweeps_the_folds_cv_defines(synthetic_root, tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "test.txt").write_text("B\n")
    (tmp_path / "y").mkdir()
    (tmp_path / "y" / "test.txt").write_text("C\n")
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        k = compose("train", overrides=["cv=group_kfold", "cv.k=4", "sweep=folds"], return_hydra_config=True)
        f = compose("train", overrides=["cv=files", f"cv.dir={tmp_path}", "sweep=folds"], return_hydra_config=True)
        louo = compose("train", overrides=["sweep=folds"], return_hydra_config=True)
    assert OmegaConf.to_container(k.hydra.sweeper.params, resolve=True) == {"cv.fold": "1,2,3,4"}
    assert OmegaConf.to_container(f.hydra.sweeper.params, resolve=True) == {"cv.fold": "x,y"}
    with pytest.raises(Exception, match="sweep=folds sweeps cv=files or cv=group_kfold"):
        OmegaConf.to_container(louo.hydra.sweeper.params, resolve=True)


def test_file_name_fields_are_kept_and_can_be_left_out_in_turn(tmp_path):
    """P016_balloon1: user P016, trial 1, condition balloon (the pattern's other named group), kept with the trial;
    cv.by=condition leaves one condition out; sweep=louo sweeps the conditions."""
    from surgformer.config import louo_users
    from surgformer.data.jigsaws import load_task
    from surgformer.data.synthetic import write_synthetic
    from surgformer.data.table import load_table
    from surgformer.data.table_map import default_columns
    from surgformer.data.write import write_table

    write_synthetic(tmp_path / "j", seed=0, task="Suturing", users="BCD", trials_per_user=2, max_seconds=8.0)
    rec = tmp_path / "rec"
    for t in load_task(tmp_path / "j", "Suturing", use_cache=False).trials:
        name = f"P0{ord(t.user) - 50:02d}_{'balloon' if t.number == 1 else 'tissue'}{t.number}"
        src = write_table(t, rec, hz=30)
        src.rename(rec / f"{name}.csv")
        (rec / f"{t.name}.labels.csv").rename(rec / f"{name}.labels.csv")
    table = {"columns": default_columns(), "pattern": r"(?P<user>P\d+)_(?P<condition>[a-z]+)(?P<trial>\d+)$"}
    data = load_table(rec, "Balloon", table, use_cache=False)
    first = data.trials[0]
    assert (first.user, first.number, first.fields) == ("P016", 1, {"condition": "balloon"})
    kw = dict(root=str(rec), task="Balloon", source="table", table=table, arm="psm", hz=10, seed=1, use_cache=False)
    dm = WindowDataModule(SPEC, cv={"name": "louo", "by": "condition", "fold": "tissue", "val_frac": 0.0}, **kw)
    dm.setup()
    assert {dm.seqs.names[i].split("_")[1][:-1] for i in dm.trial_split.test} == {"tissue"}
    assert {dm.seqs.names[i].split("_")[1][:-1] for i in dm.trial_split.train} == {"balloon"}
    assert "leave one condition out: test condition tissue" in dm.description
    cfg = OmegaConf.create({"source": "table", "root": str(rec), "task": "Balloon", "table": table})
    assert louo_users(cfg, OmegaConf.create({"by": "condition"})) == "balloon,tissue"
    with pytest.raises(ConfigError, match="cv.by=.site..*no such field"):
        WindowDataModule(SPEC, cv={"name": "louo", "by": "site", "fold": "x", "val_frac": 0.0}, **kw).setup()
