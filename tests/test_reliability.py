"""Issue 20, results that stay true when data, folders and disks change under them: one test per defect, on
copies in tmp_path, and a property-based test of every key a user sets."""

import errno
import json
import math
import os
import re
import shutil
import subprocess
import sys

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import surgformer.run as training
from surgformer.checkpoints import AtomicCheckpointIO, check_checkpoint_file
from surgformer.config import FREE, check_types, reuse_key, run_cli
from surgformer.data.jigsaws import load_task
from surgformer.data.schema import DataError
from surgformer.errors import ConfigError
from surgformer.sweep import find_done
from tests.conftest import CONF, REPO, TINY, compose_cfg, run_python, set_value

FAST = ["trainer.enable_progress_bar=false", "optim.warmup=50"]
ONE = [*TINY, *FAST, "task=gesture_pred", "+experiment=window_pred", "model.N=1", "trainer.max_epochs=1",
       "trainer.limit_train_batches=3", "trainer.limit_test_batches=2"]


def _kin(root, task, name):
    return root / task / "kinematics" / "AllGestures" / f"{name}.txt"


# 1 a re-run sweep never reuses a result made on other data
def test_the_reuse_key_changes_with_the_data(task_copy, tmp_path):
    root, task, names = task_copy
    cfg = compose_cfg("data=jigsaws", f"data.root={root}", f"data.task={task}")
    job = tmp_path / "multirun" / "sweep" / "job"
    job.mkdir(parents=True)
    key = reuse_key(cfg)
    (job / "metrics.json").write_text(json.dumps({**key, "metrics": {"test/acc": 0.5}}))
    assert find_done(tmp_path / "multirun", reuse_key(cfg)) == job / "metrics.json"
    _kin(root, task, names[-1]).unlink()  # one user's trial removed
    assert reuse_key(cfg)["data_fingerprint"] != key["data_fingerprint"]
    assert find_done(tmp_path / "multirun", reuse_key(cfg)) is None
    assert set(key) == {"config_hash", "data_fingerprint", "code_version"}


# 2 a boolean is true or false; an enumeration one of its values; a bounded number in range
@pytest.mark.parametrize("override, key", [
    ("model.causal=no", "model.causal"), ("model.causal=maybe", "model.causal"), ("test_ckpt=foo", "test_ckpt"),
    ("data.max_bad_fraction=-1", "data.max_bad_fraction"), ("data.use_cache=yes", "data.use_cache"),
    ("seed=abc", "seed"), ("data.hz=abc", "data.hz"), ("optim.lr=-1", "optim.lr"), ("data.arm=both", "data.arm"),
    ("data.features=all", "data.features"), ("task.options.smoothing=abc", "task.options.smoothing"),
    # NaN passes every comparison and inf every lower bound: each refused by name
    ("optim.lr=nan", "optim.lr"), ("optim.lr=inf", "optim.lr"), ("model.dropout=nan", "model.dropout"),
    ("data.max_bad_fraction=nan", "data.max_bad_fraction"), ("data.t_obs=inf", "data.t_obs"), ("seed=-1", "seed"),
    ("task.options.smoothing=-1", "task.options.smoothing"), ("task.options.filter_weight=inf", "filter_weight"),
])
def test_a_value_of_the_wrong_kind_names_its_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        check_types(compose_cfg(override))


# a misspelt key is refused wherever it is set: the config groups, a task module built in code, a data module
@pytest.mark.parametrize("override, key", [
    ("+data.foo=1", "data.foo"), ("+task.options.decoer=parallel", "task.options.decoer"), ("+cv.fold2=C", "cv.fold2"),
    ("+data.augment.rotate=5", "data.augment.rotate"),
])
def test_a_key_nothing_reads_is_refused_naming_it(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.") + " is not (a key|an option)"):
        check_types(compose_cfg(override))


def test_task_and_data_modules_refuse_keys_they_do_not_take():
    from surgformer.data.datamodule import WindowDataModule
    from surgformer.regimes import make_module

    with pytest.raises(ConfigError, match="task.options.decoer is not an option of gesture_recog"):
        make_module("gesture_recog", decoer="parallel")
    module = make_module("gesture_pred", hz=10)
    with pytest.raises(TypeError, match="batchsize"):
        WindowDataModule(module.spec, batchsize=32)


# 3 a run into a finished run's folder, or into a folder a live run holds, is refused and writes nothing
def test_a_finished_or_live_run_folder_is_refused(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.json").write_text("{}")
    (run / "config.yaml").write_text("original\n")
    with pytest.raises(ConfigError, match="holds a finished run"):
        training.train(compose_cfg(*ONE, output_dir=run))
    assert (run / "config.yaml").read_text() == "original\n" and not (run / ".lock").exists()
    live = tmp_path / "live"
    live.mkdir()
    (live / ".lock").write_text(str(os.getppid()))  # a live process holds it
    with pytest.raises(ConfigError, match="in use by a live run"):
        training.train(compose_cfg(*ONE, output_dir=live))
    assert not (live / "config.yaml").exists()


def test_a_stale_lock_is_taken_over(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (tmp_path / ".lock").write_text(dead.stdout.strip())  # a run that died without cleaning up
    from surgformer.folders import run_folder

    with run_folder(tmp_path, False):
        assert (tmp_path / ".lock").read_text() == str(os.getpid())
    assert not (tmp_path / ".lock").exists()


# 4 links that lead nowhere (or in a circle) are reported and skipped; the rest loads
def test_symlinks_that_lead_nowhere_are_skipped(task_copy):
    root, task, names = task_copy
    kin = root / task / "kinematics" / "AllGestures"
    (kin / f"{task}_Z001.txt").symlink_to(kin / f"{task}_Z001.txt")  # a link to itself
    (kin / f"{task}_Y001.txt").symlink_to(kin / "missing.txt")
    data = load_task(root, task, use_cache=False)
    assert sorted(t.name for t in data.trials) == sorted(names)
    said = {os.path.basename(i.path): i.message for i in data.issues if i.action == "skipped"}
    assert "loops" in said[f"{task}_Z001.txt"] and "does not exist" in said[f"{task}_Y001.txt"]


# 5 a file with no usable row is skipped whatever data.max_bad_fraction allows
def test_a_fully_unreadable_file_is_skipped_even_at_fraction_one(task_copy):
    root, task, names = task_copy
    _kin(root, task, names[0]).write_text("a b c\nnan\n" * 20)
    data = load_task(root, task, use_cache=False, max_bad_fraction=1.0)
    assert names[0] not in {t.name for t in data.trials} and len(data.trials) == len(names) - 1
    assert any("no usable row" in i.message and i.action == "skipped" for i in data.issues)


# 6 resuming from a checkpoint of another configuration is refused, naming both
@pytest.mark.slow
def test_resuming_another_configurations_checkpoint_is_refused(tmp_path):
    training.train(compose_cfg(*ONE, "data.arm=mtm", output_dir=tmp_path))
    (tmp_path / "metrics.json").unlink()  # as if stopped: keep its checkpoint
    with pytest.raises(ConfigError, match="arm: 'mtm' there, 'psm' here"):
        training.train(compose_cfg(*ONE, "data.arm=psm", "ckpt_path=last", output_dir=tmp_path))


@pytest.mark.slow
def test_resuming_on_other_data_is_refused_naming_the_data_first_and_writing_nothing(task_copy, tmp_path):
    """A checkpoint trained on one data folder, task or content is refused on another, before any file of the
    run folder is written; the first difference named is the one that matters (the task, then the data)."""
    root, task, names = task_copy
    run, small = tmp_path / "run", [*ONE, "cv.fold=B", "cv.val_frac=0"]
    training.train(compose_cfg(*small, output_dir=run))  # the synthetic data
    (run / "metrics.json").unlink()  # as if stopped: keep its checkpoint
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    # the real copy is another task; the synthetic stand-in the same task in another folder
    with pytest.raises(ConfigError, match=r"\((data.task: 'Suturing' there, 'Knot_Tying'|data.root: 'None' there)"):
        training.train(compose_cfg(*small, "data=jigsaws", f"data.root={root}", f"data.task={task}",
                                   "ckpt_path=last", output_dir=run))
    ckpt = check_checkpoint_file(run / "checkpoints" / "last.ckpt")  # another task: named before anything else
    recog = training.configured_module(compose_cfg(*TINY, "+experiment=window_recog", "data.arm=psm"), 0)
    with pytest.raises(ConfigError, match=r"\(task: 'gesture_pred' there, 'gesture_recog' here, data.root"):
        training._resume_path((run / "last.ckpt", ckpt), recog, {**ckpt["surgformer"]["data"], "root": "/x"})
    with pytest.raises(ConfigError, match=r"\(data.fold: 'B' there, 'C' here"):
        training.train(compose_cfg(*small, "cv.fold=C", "ckpt_path=last", output_dir=run))
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before  # config.yaml included


# 7 a full disk never leaves a truncated checkpoint: the previous one stays whole and resumable
@pytest.mark.slow
def test_a_full_disk_keeps_the_previous_last_checkpoint_resumable(tmp_path, monkeypatch):
    import lightning.fabric.plugins.io.torch_io as torch_io

    real, saves = torch_io._atomic_save, []

    def full_disk(checkpoint, path):
        saves.append("last" in str(path))
        if sum(saves) > 1 and saves[-1]:  # the second epoch's last.ckpt: the disk is full halfway through
            with open(path, "wb") as f:
                f.write(b"PK\x03\x04 half")
            raise OSError(errno.ENOSPC, "No space left on device")
        real(checkpoint, path)

    monkeypatch.setattr(torch_io, "_atomic_save", full_disk)
    run = [*ONE, "trainer.max_epochs=2"]
    with pytest.raises(OSError, match="No space left"):
        training.train(compose_cfg(*run, output_dir=tmp_path))
    last = tmp_path / "checkpoints" / "last.ckpt"
    assert check_checkpoint_file(last)["epoch"] == 0  # the first epoch's, whole
    assert not [p for p in last.parent.iterdir() if p.name.endswith(".tmp")]
    monkeypatch.setattr(torch_io, "_atomic_save", real)
    training.train(compose_cfg(*run, "ckpt_path=last", output_dir=tmp_path))
    assert json.loads((tmp_path / "metrics.json").read_text())["epochs"] == 2


def test_the_atomic_writer_replaces_whole_or_not_at_all(tmp_path, monkeypatch):
    io, path = AtomicCheckpointIO(), tmp_path / "c.ckpt"
    io.save_checkpoint({"state_dict": {"w": torch.ones(2)}}, path)
    monkeypatch.setattr(torch, "save", lambda *a, **k: (_ for _ in ()).throw(OSError(errno.ENOSPC, "full")))
    with pytest.raises(OSError):
        io.save_checkpoint({"state_dict": {"w": torch.zeros(2)}}, path)
    assert torch.load(path, weights_only=True)["state_dict"]["w"].tolist() == [1.0, 1.0]


# 8 a training run says which files the reader repaired or skipped, and keeps the list
@pytest.mark.slow
def test_a_training_run_reports_its_data_repairs(task_copy, tmp_path, caplog):
    root, task, names = task_copy
    lines = _kin(root, task, names[0]).read_text().splitlines()
    lines[7] = " ".join(["nan"] * 76)
    _kin(root, task, names[0]).write_text("\n".join(lines) + "\n")
    cfg = compose_cfg(*FAST, "task=gesture_pred", "+experiment=window_pred", "model.N=1", "trainer.max_epochs=1",
                      "trainer.limit_train_batches=2", "data=jigsaws", f"data.root={root}", f"data.task={task}",
                      "cv.fold=B", "cv.val_frac=0", output_dir=tmp_path / "run")
    with caplog.at_level("WARNING", logger="surgformer"):
        training.train(cfg)
    assert any("1 files repaired" in r.getMessage() for r in caplog.records)
    issues = json.loads((tmp_path / "run" / "metrics.json").read_text())["data_issues"]
    assert any(f"{names[0]}.txt:8" in i and "repaired" in i for i in issues)


# 9 one line and exit 2, not a traceback
@pytest.mark.slow
@pytest.mark.parametrize("args, said", [  # Hydra's own errors (the project's: test_an_unknown_model_key_exits_2)
    (["model.dropuot=0.1"], "dropuot"),
])
def test_train_py_says_one_line_and_exits_2(tmp_path, args, said):
    r = run_python(["train.py", *args, f"hydra.run.dir={tmp_path}/run"])
    assert r.returncode == 2 and said in r.stderr and "Traceback" not in r.stderr, r.stderr[-1500:]


def test_the_command_lines_exit_2_with_one_line(tmp_path, capsys):
    from surgformer import cascade, evaluate, export

    plain = tmp_path / "plain.ckpt"
    torch.save({"state_dict": {}}, plain)  # a torch file, not a Lightning checkpoint
    assert run_cli(export.main, ["--ckpt", str(plain), "--out", str(tmp_path / "m.pt")]) == 2
    assert "not a surgformer checkpoint" in capsys.readouterr().err
    run = tmp_path / "sweep" / "cv.fold=B"
    run.mkdir(parents=True)
    (run / "checkpoints").mkdir()
    (run / "metrics.json").write_text(json.dumps({"task": "traj_pred", "fold": "B", "metrics": {}}))
    assert run_cli(cascade.main, ["--recog", str(tmp_path / "sweep"), "--pred", str(tmp_path / "sweep"),
                                  "--out", str(tmp_path / "c")]) == 2
    assert "no finished LOUO gesture_recog run" in capsys.readouterr().err
    assert run_cli(evaluate.main, [str(tmp_path / "sweep"), "--out", str(tmp_path / "e"), "foo"]) == 2
    assert "key=value" in capsys.readouterr().err


def test_a_missing_checkpoint_to_resume_is_said_before_any_data_is_read(tmp_path, monkeypatch):
    monkeypatch.setattr(training, "build", lambda *a: pytest.fail("data was read"))
    with pytest.raises(ConfigError, match="no checkpoint at"):
        training.train(compose_cfg(*ONE, "ckpt_path=last", output_dir=tmp_path))


# 10 test_ckpt=best without validation trials says what it tests
@pytest.mark.slow
def test_best_without_validation_trials_says_it_tests_the_last_epoch(tmp_path, caplog):
    with caplog.at_level("WARNING", logger="surgformer"):
        training.train(compose_cfg(*ONE, "cv.val_frac=0", "test_ckpt=best", output_dir=tmp_path))
    assert any("no validation trials" in r.getMessage() for r in caplog.records)
    assert json.loads((tmp_path / "metrics.json").read_text())["tested_checkpoint"] == "last"


# every key a user sets: a value of the wrong kind is a config error naming the key (or a documented repair)
def _user_keys():
    import yaml

    keys = {}

    def walk(d, prefix):
        for k, v in d.items():
            if k in ("defaults", "_target_", "name", "source", "root", "fold", "synthetic", "cache_dir", "task"):
                continue
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            elif v is not None and not (isinstance(v, str) and "${" in v):
                keys[f"{prefix}{k}"] = v

    for group in ("data/synthetic", "cv/louo", "trainer/default"):
        walk(yaml.safe_load((CONF / f"{group}.yaml").read_text()), group.split("/")[0] + ".")
    walk({k: v for k, v in yaml.safe_load((CONF / "model" / "mstcn.yaml").read_text()).items()}, "model.")
    from surgformer.tasks.recognition import RecognitionOptions

    walk(RecognitionOptions().as_dict(), "task.options.")
    keys.pop("data.task", None)
    walk({k: v for k, v in yaml.safe_load((CONF / "train.yaml").read_text()).items()
          if k in ("seed", "test_ckpt", "reuse", "optim")}, "")
    from surgformer.config import FREE  # free-form keys (Lightning's devices, precision, ...), checked by Lightning

    return {k: v for k, v in keys.items() if k not in (*FREE, "task.options.start", "task.options.decoder")}


USER_KEYS = _user_keys()


def _bad_value(default):
    if isinstance(default, bool):
        return st.sampled_from(["no", "maybe", "1.5", "abc"])
    if isinstance(default, (int, float)):
        return st.sampled_from(["abc", "true", "[1]"])
    return st.sampled_from(["not_a_choice", "123"])


@pytest.mark.slow
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.sampled_from(sorted(USER_KEYS)).flatmap(lambda k: st.tuples(st.just(k), _bad_value(USER_KEYS[k]))))
def test_any_wrong_kind_of_value_for_a_user_key_is_refused_naming_it(key_value):
    key, value = key_value
    cfg = compose_cfg(f"{key}={value}")
    with pytest.raises(ConfigError, match=key.rsplit(".", 1)[-1]):
        check_types(cfg)
        training.build(cfg, 0)  # what the type check lets through, the task's or model's own check refuses


def test_the_property_test_covers_every_group_a_user_sets():
    groups = {k.split(".")[0] if k.count(".") else k for k in USER_KEYS}
    assert {"data", "cv", "trainer", "model", "task", "optim", "seed", "test_ckpt", "reuse"} <= groups
    assert {"model.causal", "task.options.filter", "data.augment.rotate_deg", "optim.betas"} <= set(USER_KEYS)


def test_the_fingerprint_follows_folder_links_and_sees_an_edit_that_keeps_size_and_time(task_copy, tmp_path):
    """The fingerprint sees exactly what the reader reads: through a linked transcriptions/ folder too, and an
    edited byte even where the file keeps its size and modification time."""
    from surgformer.config import data_fingerprint

    root, task, names = task_copy
    real = tmp_path / "elsewhere"
    (root / task / "transcriptions").rename(real)
    (root / task / "transcriptions").symlink_to(real, target_is_directory=True)
    data = {"source": "jigsaws", "root": str(root), "task": task}
    before = data_fingerprint(data)
    (real / f"{names[-1]}.txt").unlink()  # a user's transcription removed behind the link
    assert data_fingerprint(data) != before
    after_removal = data_fingerprint(data)
    path = _kin(root, task, names[0])
    st = path.stat()
    body = bytearray(path.read_bytes())
    i = body.index(b"0")
    body[i:i + 1] = b"1"  # one digit changed: same size
    path.write_bytes(bytes(body))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))  # same modification time
    assert path.stat().st_size == st.st_size and data_fingerprint(data) != after_removal


def test_a_damaged_parse_cache_entry_is_parsed_again_and_said_once(task_copy, tmp_path):
    import warnings

    import numpy as np

    root, task, _ = task_copy
    cache = tmp_path / "cache_damaged"
    first = load_task(root, task, cache_dir=cache)
    entries = sorted((cache / "parsed").rglob("*.npy"))
    for npy in entries[:2]:  # the array bodies damaged, their headers intact
        body = bytearray(npy.read_bytes())
        body[-400:] = b"\x7f" * 400
        npy.write_bytes(bytes(body))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        again = load_task(root, task, cache_dir=cache)
    assert all(np.array_equal(a.kinematics, b.kinematics) for a, b in zip(first.trials, again.trials))
    said = [w for w in caught if "damaged parse cache entry" in str(w.message)]
    assert len(said) == 2 and all(str(root) in str(w.message) for w in said)
    with warnings.catch_warnings(record=True) as caught:  # rewritten whole: nothing more to say
        warnings.simplefilter("always")
        load_task(root, task, cache_dir=cache)
    assert not [w for w in caught if "parse cache" in str(w.message)]


def test_a_cache_that_cannot_be_written_is_said_once_not_once_per_file(task_copy, tmp_path):
    import warnings

    root, task, names = task_copy
    blocked = tmp_path / "not_a_folder"
    blocked.write_text("a file where the cache folder would be")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        data = load_task(root, task, cache_dir=blocked)
    assert len(data.trials) == len(names)
    said = [w for w in caught if "cannot write parse cache" in str(w.message)]
    assert len(said) == 1 and "parsed each time" in str(said[0].message)


def test_one_recording_under_two_names_is_noted_and_never_on_both_sides_of_a_split(task_copy):
    from surgformer.data.datamodule import TrialDataModule
    from surgformer.data.windows import WindowSpec

    root, task, names = task_copy
    copy = names[0][:-4] + "C006"  # B001's recording again, as another user's trial
    for sub in ("kinematics/AllGestures", "transcriptions"):
        shutil.copy(root / task / sub / f"{names[0]}.txt", root / task / sub / f"{copy}.txt")
    data = load_task(root, task, use_cache=False)
    assert [i for i in data.issues if copy in i.message and names[0] in i.message and i.action == "note"]

    def split(fold):
        dm = TrialDataModule(WindowSpec(0, 10, 10), root=str(root), task=task, source="jigsaws", hz=10,
                             cv={"name": "louo", "fold": fold, "val_frac": 0.0}, use_cache=False)
        dm.setup()
        return dm

    with pytest.raises(DataError, match=f"{names[0]} and {copy} are one recording .* on both sides of the split"):
        split(names[0][-4])  # B tests B001 while its copy C006 trains
    assert split(names[2][-4]).trial_split.test  # D: both copies train, nothing leaks into the test user


def test_a_near_identical_copy_is_one_recording_and_another_trial_of_its_length_is_not(task_copy):
    """Re-saved with 5 digits and a little noise, a recording is still the same one; another recording cut to the
    same number of frames is not."""
    import numpy as np

    root, task, names = task_copy
    kin = root / task / "kinematics/AllGestures"
    x = np.loadtxt(kin / f"{names[0]}.txt")
    noisy = x + np.random.default_rng(0).normal(0, 1e-5, x.shape) * (x.std(0) + 1e-9)
    np.savetxt(kin / f"{names[0][:-4]}C006.txt", noisy, fmt="%.5e")
    other = np.loadtxt(kin / f"{names[1]}.txt")
    np.savetxt(kin / f"{names[0][:-4]}C007.txt", np.resize(other, x.shape), fmt="%.9e")  # same length, not a copy
    for name in ("C006", "C007"):
        shutil.copy(root / task / "transcriptions" / f"{names[0]}.txt",
                    root / task / "transcriptions" / f"{names[0][:-4]}{name}.txt")
    data = load_task(root, task, use_cache=False)
    assert data.copies == [[names[0], f"{names[0][:-4]}C006"]]


@pytest.mark.slow
def test_a_run_with_no_logger_trains_and_records(tmp_path):
    training.train(compose_cfg(*ONE, "logger=none", output_dir=tmp_path))
    assert "test/acc" in json.loads((tmp_path / "metrics.json").read_text())["metrics"]


def test_export_into_a_path_under_a_file_is_one_line(tmp_path, capsys):
    from surgformer import export

    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert run_cli(export.main, ["--ckpt", str(tmp_path / "none.ckpt"), "--out", str(blocker / "model.pt")]) == 2
    assert f"--out {blocker / 'model.pt'}: {blocker} is a file, not a folder" in capsys.readouterr().err


def test_a_run_folder_under_a_file_is_one_line_naming_the_key(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    r = run_python(["train.py", f"hydra.run.dir={blocker}/run"])
    assert r.returncode == 2 and f"hydra.run.dir={blocker}/run: {blocker} is a file, not a folder" in r.stderr
    assert "Traceback" not in r.stderr and blocker.read_text() == "x"


def test_a_sweep_job_whose_folder_another_run_holds_is_not_run_and_its_verdicts_are_left(tmp_path, monkeypatch):
    from surgformer import sweep

    job = tmp_path / "multirun" / "s" / "cv.fold=B"
    job.mkdir(parents=True)
    (job / ".lock").write_text(str(os.getppid()))  # another sweep's live job holds it
    (job / "failed.json").write_text('{"error": "theirs"}')
    cfg = compose_cfg(*ONE, output_dir=job)
    assert math.isnan(sweep._run_sweep_job(cfg, job))
    assert (job / "failed.json").read_text() == '{"error": "theirs"}' and not (job / "skipped.json").exists()


def test_a_full_disk_in_a_plain_run_is_one_line_that_says_what_is_kept(tmp_path, monkeypatch, capsys):
    from types import SimpleNamespace

    from hydra.types import RunMode

    from surgformer import sweep

    def full(cfg, console=True):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "checkpoints" / "last.ckpt.tmp"))

    monkeypatch.setattr(sweep, "train", full)
    monkeypatch.setattr(sweep.HydraConfig, "get", staticmethod(lambda: SimpleNamespace(mode=RunMode.RUN)))
    with pytest.raises(SystemExit) as e:
        sweep.run_job(compose_cfg(*ONE, output_dir=tmp_path))
    err = capsys.readouterr().err
    assert e.value.code == 1 and len(err.strip().splitlines()) == 1
    assert "no space left on device" in err and "the last complete checkpoint is kept" in err
    assert "ckpt_path=last" in err


def test_implausible_readings_are_repaired_like_nan_rows_naming_file_line_and_column(task_copy, tmp_path):
    """A finite 1e30 in metres would ruin its feature's normalisation: it is a bad row, named and repaired."""
    import numpy as np

    root, task, names = task_copy
    path = _kin(root, task, names[0])
    set_value(path, 9, 0, "1e30")
    data = load_task(root, task, use_cache=False)
    issue = next(i for i in data.issues if i.path == str(path))
    assert issue.line == 10 and issue.action == "repaired" and "implausible value 1e+30 in column 1" in issue.message
    trial = next(t for t in data.trials if t.name == names[0])
    assert np.abs(trial.kinematics[:, 0]).max() < 10  # interpolated from its neighbours


def test_a_table_row_with_a_zero_quaternion_or_an_implausible_value_is_dropped_and_named(tmp_path):
    import numpy as np

    from surgformer.data.table import parse_table
    from surgformer.data.table_map import TableSpec
    from surgformer.data.write import default_columns

    cols = default_columns()
    spec = TableSpec.from_config({"columns": {"psm_left": cols["psm_left"]}})
    head = ["time", *[c for cs in cols["psm_left"].values() for c in ([cs] if isinstance(cs, str) else cs)]]
    good = ["0.1", "0.2", "0.3", "0", "0", "0", "1", "0", "0", "0", "0", "0", "0", "0.5"]
    rows = [[f"{i / 30:.4f}", *good] for i in range(40)]
    rows[5][4:8] = ["0", "0", "0", "0"]  # a quaternion of zero norm
    rows[9][1] = "1e30"  # a position no tool reaches
    body = "\n".join(",".join(r) for r in [head, *rows]) + "\n"
    kin, issues, _ = parse_table("rec.csv", body.encode(), spec, max_bad_fraction=0.1)
    said = {i.line: i.message for i in issues}
    assert "quaternion of zero norm" in said[7] and "implausible pos value 1e+30" in said[11]
    assert np.abs(kin[:, 38 + 3:38 + 12].reshape(-1, 3, 3) - np.eye(3)).max() < 1e-5  # the dropped rows: not read


def _numeric_keys() -> dict[str, tuple[object, object]]:
    """Every numeric key of every composed config (each model, data source, cv and task), with a config that has
    it and its default; keys whose default is null but take a number are named in RANGES."""
    from omegaconf import OmegaConf

    conf = REPO / "conf"
    groups = [[f"model={p.stem}"] for p in sorted((conf / "model").glob("*.yaml"))]
    groups += [[f"data={p.stem}", "data.root=/nowhere"] for p in sorted((conf / "data").glob("*.yaml"))]
    groups += [[f"cv={p.stem}"] for p in sorted((conf / "cv").glob("*.yaml"))]
    groups += [[f"task={t}"] for t in ("gesture_recog", "gesture_pred", "traj_pred")]
    found = {}

    def walk(node, cfg, prefix=""):
        for k, v in node.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict):
                walk(v, cfg, key + ".")
            elif (isinstance(v, (int, float)) and not isinstance(v, bool)) or (
                    isinstance(v, list) and v and all(isinstance(x, float) for x in v)):
                found.setdefault(key, (cfg, v))

    for overrides in groups:
        cfg = compose_cfg(*overrides)
        c = OmegaConf.to_container(cfg)
        for skip in ("hydra", "paths", "callbacks", "logger"):
            c.pop(skip, None)
        c["task"].pop("options")  # the task's dataclass ranges them (tests/test_options.py)
        walk(c, cfg)
    return found


NUMERIC = _numeric_keys()


def test_every_numeric_key_has_a_range():
    """A numeric key added to conf/ without a range in config.RANGES (or the free-form list) fails here."""
    from surgformer.config import RANGES

    assert {"model.width", "data.augment.scale", "optim.betas", "trainer.max_epochs", "cv.val_frac"} <= set(NUMERIC)
    unranged = sorted(k for k in NUMERIC if k not in RANGES and k not in FREE)
    assert not unranged, f"numeric keys with no range in surgformer/config.py RANGES: {unranged}"


@pytest.mark.parametrize("key", sorted(k for k in NUMERIC if k not in FREE))
def test_every_numeric_key_refuses_nan_inf_out_of_range_strings_and_lists_naming_it(key):
    from omegaconf import OmegaConf

    from surgformer.config import RANGES, check_ranges

    base, default = NUMERIC[key]
    lo, hi = RANGES[key]
    for value in (math.nan, math.inf, -math.inf, -1, 0, "abc", [1], lo - 1, (hi or 0) + 1, 2**40):
        inside = isinstance(value, (int, float)) and math.isfinite(value) and lo <= value <= (hi or math.inf)
        if isinstance(default, list):  # a list key: each element in range, anything else refused
            value = [value] * len(default)
        cfg = base.copy()
        OmegaConf.update(cfg, key, value, force_add=True)
        if inside:  # the range takes it (whether the model or Lightning does is theirs to say: other tests)
            check_ranges(cfg)
            continue
        with pytest.raises(ConfigError, match=re.escape(key)):
            check_types(cfg)


def test_a_reading_far_outside_the_training_users_range_is_a_repaired_bad_row_and_many_refuse_the_recording(
        task_copy):
    """Finite and within a sensor's plausible magnitude, but 50 times beyond anything the training users recorded:
    named with its recording, line and column and interpolated; a recording mostly like that is refused."""
    from surgformer.data.datamodule import TrialDataModule
    from surgformer.data.windows import WindowSpec

    root, task, names = task_copy
    test = names[0]  # fold B's test user
    path = _kin(root, task, test)
    rows = path.read_text().splitlines()
    cols = rows[100].split()
    column = 38 + 12  # psm_left_vx (m/s): well within the 100 m/s plausible limit
    cols[column] = "20.0"
    rows[100] = " ".join(cols)
    path.write_text("\n".join(rows) + "\n")

    def setup():
        dm = TrialDataModule(WindowSpec(0, 10, 10), root=str(root), task=task, source="jigsaws", hz=10, arm="psm",
                             cv={"name": "louo", "fold": test[-4], "val_frac": 0.0}, use_cache=False)
        dm.setup()
        return dm

    dm = setup()
    said = [i for i in dm.data.issues if "training users' range" in i.message]
    assert len(said) == 1 and said[0].path == test and said[0].line == 101 and f"column {column + 1}" in said[0].message
    trial = dm.data.trials[[t.name for t in dm.data.trials].index(test)]
    assert abs(trial.kinematics[100, column]) < 1.0  # interpolated from its neighbours
    # the test user's recording in other units throughout (x1000): the training users' range says so, by name
    import numpy as np

    x = np.loadtxt(path)
    x[:, 38:76] *= 1000.0
    x[:, [38 + 3 + k for k in range(9)] + [57 + 3 + k for k in range(9)]] /= 1000.0  # rotations stay rotations
    np.savetxt(path, np.clip(x, -9.0, 9.0), fmt="%.6e")  # under the plausible limits: only the range can tell
    with pytest.raises(DataError, match=f"{test}: .* rows are far outside the training users' range"):
        setup()
