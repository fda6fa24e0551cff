"""Bad input and faults as a new user meets them (issue 14): each gives a clear error naming what is wrong, and
nothing already loaded or written is lost. Copies live in tmp_path, never in ../shared."""

import json
import signal
import time
import zipfile

import numpy as np
import pytest
import torch

import surgformer.run as training
from surgformer.checkpoints import CheckpointError, load_module
from surgformer.data.jigsaws import load_task, parse_transcription
from surgformer.errors import ConfigError
from tests.conftest import REPO, TINY, compose_cfg, run_python, set_value, start_python

FAST = ["trainer.enable_progress_bar=false", "optim.warmup=50"]
ONE = [*TINY, *FAST, "task=gesture_pred", "+experiment=window_pred", "model.N=1", "trainer.max_epochs=1",
       "trainer.limit_train_batches=3", "trainer.limit_test_batches=2"]


def _cli(module: str, args, capsys):
    """`python -m surgformer.<module> ARGS` in this process: (exit code, stdout, stderr)."""
    import importlib

    from surgformer.config import run_cli

    mod = importlib.import_module(f"surgformer.{module}")
    main = getattr(mod, "main", None) or importlib.import_module(f"surgformer.{module}.__main__").main
    capsys.readouterr()
    rc = run_cli(main, [str(a) for a in args])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _kin(root, task, name):
    return root / task / "kinematics" / "AllGestures" / f"{name}.txt"


# 1 ------------------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_a_nan_row_is_repaired_with_the_parse_cache_on_and_on_every_rerun(task_copy, tmp_path, capsys, monkeypatch):
    root, task, names = task_copy
    path = _kin(root, task, names[0])
    lines = path.read_text().splitlines()
    lines[7] = " ".join(["nan"] * 76)
    path.write_text("\n".join(lines) + "\n")
    monkeypatch.setenv("SURGFORMER_CACHE", str(tmp_path / "cache"))
    for _ in range(2):  # parsed into the cache, then served from it
        rc, out, err = _cli("data", [root, "--task", task], capsys)
        assert rc == 0, err
        assert f"{names[0]}.txt:8: non-finite value (NaN/inf); filled by interpolation" in out
        assert f"labelled trials used: {len(names)}" in out
    assert len(list((tmp_path / "cache").rglob("*.npy"))) == len(names)


# 2 ------------------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_data_jigsaws_without_a_root_stops_naming_data_root(tmp_path):
    with pytest.raises(ConfigError, match="data=jigsaws needs data.root"):
        training.train(compose_cfg("data=jigsaws", "data.task=Knot_Tying", output_dir=tmp_path))
    assert not (tmp_path / "metrics.json").exists() and not (tmp_path / "checkpoints").exists()
    # (train.py exits 2 with one line for a ConfigError: test_structure)


# 3 ------------------------------------------------------------------------------------------------------------
def test_a_value_beyond_float32_is_a_bad_row_and_a_bad_frame(task_copy):
    from surgformer.stream import FrameError, check_frame

    root, task, names = task_copy
    path = _kin(root, task, names[1])
    set_value(path, 12, 3, "1e39")
    data = load_task(root, task, use_cache=False)
    (issue,) = [i for i in data.issues if i.path.endswith(f"{names[1]}.txt")]
    assert issue.line == 13 and "beyond float32's range" in issue.message and issue.action == "repaired"
    trial = next(t for t in data.trials if t.name == names[1])
    assert np.isfinite(trial.kinematics).all()
    with pytest.raises(FrameError, match="float32 range in column 4"):
        check_frame([float(v) for v in path.read_text().splitlines()[12].split()])


@pytest.mark.slow
def test_a_training_loss_that_becomes_nan_stops_the_run(tmp_path, monkeypatch):
    build = training.build

    def poisoned(cfg, seed):
        module, dm = build(cfg, seed)
        dm.sets["train"].feats[:] = float("inf")  # every training window sees an inf feature
        return module, dm

    monkeypatch.setattr(training, "build", poisoned)
    with pytest.raises(FloatingPointError, match="training loss became nan"):
        training.train(compose_cfg(*ONE, output_dir=tmp_path))
    assert not (tmp_path / "metrics.json").exists()


# 4 ------------------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_a_sweep_rerun_three_times_into_one_folder_trains_each_job_once(tmp_path):
    args = [str(REPO / "train.py"), "-m", *ONE, "model.d_ff=16,32", f"hydra.sweep.dir={tmp_path / 'sweep'}"]
    for _ in range(3):
        r = run_python(args, cwd=tmp_path)
        assert r.returncode == 0, r.stderr[-3000:]
    jobs = [p for p in (tmp_path / "sweep").iterdir() if (p / "metrics.json").is_file()]
    assert len(jobs) == 2
    for job in jobs:  # one training each: TensorBoard files of one process only, and the original record kept
        pids = {p.name.split(".")[5] for p in (job / "tb").glob("events.out.tfevents.*")}
        assert len(pids) == 1
        assert "reused_from" not in json.loads((job / "metrics.json").read_text())


# 5 ------------------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_sigterm_mid_epoch_exits_143_and_resumes_to_the_same_metrics(tmp_path, caplog):
    # about 80 batches an epoch (2-3 s here), so the signal lands inside one
    args = [*TINY, *FAST, "data.synthetic.max_seconds=36", "task=gesture_pred", "+experiment=window_pred", "model.N=1",
            "trainer.max_epochs=2", "trainer.limit_test_batches=3", "seed=5"]
    run = tmp_path / "run"
    proc = start_python(["train.py", *args, f"hydra.run.dir={run}"])
    deadline = time.time() + 300
    while not (run / "checkpoints" / "last.ckpt").is_file() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    time.sleep(0.5)  # into the second epoch
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 143, err[-2000:]
    assert "stopped by SIGTERM in epoch 2 of 2" in err and "ckpt_path=last" in err  # the epoch the log was in
    assert not (run / "metrics.json").exists() and (run / "checkpoints" / "last.ckpt").is_file()
    # the resumed and the uninterrupted run in this process (the signal's path needed its own process)
    with caplog.at_level("INFO"):
        training.train(compose_cfg(*args, "ckpt_path=last", output_dir=run))
    assert f"Restoring states from the checkpoint path at {run / 'checkpoints' / 'last.ckpt'}" in caplog.text
    resumed = json.loads((run / "metrics.json").read_text())
    straight = tmp_path / "straight"
    training.train(compose_cfg(*args, output_dir=straight))
    expected = json.loads((straight / "metrics.json").read_text())
    assert resumed["epochs"] == expected["epochs"] == 2
    assert resumed["metrics"] == pytest.approx(expected["metrics"], abs=1e-6)


# 6 ------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def pred_ckpt(tmp_path_factory):
    d = tmp_path_factory.mktemp("pred")
    training.train(compose_cfg(*ONE, "data.arm=psm", output_dir=d))
    return d / "checkpoints" / "last.ckpt"


@pytest.mark.slow
def test_a_skipped_frame_keeps_the_streams_clock(pred_ckpt, synthetic_root, tmp_path, capsys):
    from surgformer import stream
    from surgformer.config import run_cli  # what `python -m surgformer.stream` runs

    src = synthetic_root / "Suturing" / "kinematics" / "AllGestures" / "Suturing_B001.txt"
    tr = synthetic_root / "Suturing" / "transcriptions" / "Suturing_B001.txt"
    lines = src.read_text().splitlines()[:150]
    bad, held = list(lines), list(lines)
    bad[61] = "not a row"  # frame 61: a 10 Hz sample (61 is not; 60 is) and the one after
    bad[60] = " ".join(bad[60].split()[:40])
    held[60] = held[61] = held[59]  # what a gap means: the last good frame stands in
    outs = {}
    for name, rows in (("bad", bad), ("held", held)):
        f = tmp_path / f"{name}.txt"
        f.write_text("\n".join(rows) + "\n")
        rc = run_cli(stream.main, ["--ckpt", str(pred_ckpt), "--replay", str(f), "--transcription", str(tr),
                                   "--out", str(tmp_path / f"{name}.csv")])
        assert rc == 0, capsys.readouterr().err
        outs[name] = (tmp_path / f"{name}.csv").read_text().splitlines()[1:]
    assert "150 frames" in capsys.readouterr().out
    frames = [int(row.split(",")[1]) for row in outs["bad"]]
    assert frames == [int(row.split(",")[0]) - 1 for row in outs["bad"]] and frames[0] % 3 == 0
    # the same outputs at the same file frames as the stream that was given the held frames (60 gives none)
    strip = [row.rsplit(",", 1)[0] for row in outs["bad"]]
    assert strip == [row.rsplit(",", 1)[0] for row in outs["held"] if row.split(",")[1] != "60"]
    assert len(frames) > 5 and all(f % 3 == 0 for f in frames)  # the 10 Hz samples stay on the file's clock


@pytest.mark.slow
def test_a_replay_with_no_usable_frame_is_a_data_error(pred_ckpt, tmp_path, capsys):
    f = tmp_path / "junk.txt"
    f.write_text("a b c\n\x00\x01\nnan\n")
    tr = tmp_path / "t.txt"
    tr.write_text("1 3 G1\n")
    rc, _, err = _cli("stream", ["--ckpt", pred_ckpt, "--replay", f, "--transcription", tr], capsys)
    assert rc == 2 and f"{f}: no usable frame (3 rows, 3 bad)" in err
    empty = tmp_path / "empty.txt"
    empty.write_text("")
    rc, _, err = _cli("stream", ["--ckpt", pred_ckpt, "--replay", empty, "--transcription", tr], capsys)
    assert rc == 2 and "no usable frame (0 rows" in err


# 7, 10 ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("override, key", [
    ("trainer.max_epochs=0", "trainer.max_epochs"), ("data.batch_size=0", "data.batch_size"),
    ("data.batch_size=-4", "data.batch_size"), ("data.hz=0", "data.hz"), ("data.hz=7", "data.hz"),
    ("data.t_obs=0", "data.t_obs"), ("data.t_pred=-1", "data.t_pred"), ("data.trials_per_batch=0",
                                                                        "data.trials_per_batch"),
    ("cv.val_frac=1.5", "cv.val_frac"),
])
def test_bad_config_values_fail_before_any_data_is_read(tmp_path, monkeypatch, override, key):
    monkeypatch.setattr("surgformer.data.datamodule.load_data", lambda *a, **k: pytest.fail("data was read"))
    with pytest.raises(ValueError, match=key.split(".")[-1]):
        training.train(compose_cfg(*ONE, override, output_dir=tmp_path))


@pytest.mark.slow
def test_a_run_that_trained_no_step_records_nothing(tmp_path):
    with pytest.raises(ConfigError, match="trained no step"):
        training.train(compose_cfg(*ONE, "trainer.limit_train_batches=0", output_dir=tmp_path))
    assert not (tmp_path / "metrics.json").exists()


# 8 ------------------------------------------------------------------------------------------------------------
def _job(sweep, name, text):
    d = sweep / name
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "overrides.yaml").write_text(f"- cv.fold={name[-1]}\n")
    (d / "metrics.json").write_text(text)
    return d


@pytest.mark.slow
def test_the_report_lists_corrupt_records_as_failed_and_goes_on(tmp_path, capsys):
    sweep = tmp_path / "sweep"
    good = {"task": "gesture_pred", "arm": "mtm", "data_task": "Suturing", "data_root": "synthetic", "fold": "B",
            "metrics": {"test/acc": 0.5}}
    _job(sweep, "cv.fold=B", json.dumps(good))
    for name, text in (("cv.fold=C", '{"task": "gesture_pred", "metr'), ("cv.fold=D", ""),
                       ("cv.fold=E", json.dumps({"task": "gesture_pred"}))):
        _job(sweep, name, text)
    rc, _, err = _cli("report", [sweep], capsys)
    assert rc == 0, err
    report = (sweep / "report.md").read_text()
    assert "1 done, 3 failed" in report
    for name in ("cv.fold=C", "cv.fold=D", "cv.fold=E"):
        assert f"{sweep / name / 'metrics.json'}" in report


@pytest.mark.slow
def test_the_report_refuses_a_folder_that_holds_no_sweep(tmp_path, pred_ckpt, synthetic_root, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    run = pred_ckpt.parent.parent  # a plain run folder
    for folder in (empty, run, synthetic_root):  # an empty folder, a plain run, a data folder
        before = sorted(p.name for p in folder.iterdir())
        rc, _, err = _cli("report", [folder], capsys)
        assert rc == 2 and "holds no sweep" in err and "Traceback" not in err
        assert sorted(p.name for p in folder.iterdir()) == before  # nothing written
    rc, _, err = _cli("report", [tmp_path / "missing"], capsys)
    assert rc == 2 and err.strip() == f"error: {tmp_path / 'missing'}: no such folder"


# 9 ------------------------------------------------------------------------------------------------------------
def _corrupt(kind, good, path):
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "random":
        path.write_bytes(np.random.default_rng(0).bytes(4000))
    elif kind == "truncated":
        path.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    else:  # a payload that would run code if unpickled without weights_only
        ckpt = torch.load(good, weights_only=True)
        ckpt["extra"] = zipfile.ZipInfo("x")  # any object that is not a tensor or plain data
        torch.save(ckpt, path)


MESSAGES = {"empty": "empty file", "random": "not a checkpoint", "truncated": "truncated or damaged",
            "object": "holds objects other than tensors"}


@pytest.mark.slow
@pytest.mark.parametrize("kind", list(MESSAGES))
def test_corrupt_checkpoints_get_one_clear_message(kind, pred_ckpt, tmp_path, capsys, monkeypatch):
    bad = tmp_path / "last.ckpt"
    _corrupt(kind, pred_ckpt, bad)
    with pytest.raises(CheckpointError, match=MESSAGES[kind]) as e:
        load_module(bad)
    assert "weights_only=False" not in str(e.value)
    # resuming a run from it: the same message, before Lightning touches it
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    bad.rename(run / "checkpoints" / "last.ckpt")
    monkeypatch.setattr(training, "build", lambda *a: pytest.fail("data was read before the checkpoint was checked"))
    with pytest.raises(CheckpointError, match=MESSAGES[kind]):
        training.train(compose_cfg(*ONE, "ckpt_path=last", output_dir=run))
    from surgformer import stream
    from surgformer.config import run_cli  # what `python -m surgformer.stream` runs

    assert run_cli(stream.main, ["--ckpt", str(run / "checkpoints" / "last.ckpt"), "--replay", str(bad)]) == 2
    err = capsys.readouterr().err
    assert MESSAGES[kind] in err and "weights_only=False" not in err


# 11 -----------------------------------------------------------------------------------------------------------
def test_a_skipped_trial_names_its_reason_with_one_tag(task_copy):
    root, task, names = task_copy
    path = _kin(root, task, names[0])
    lines = path.read_text().splitlines()
    for i in range(0, len(lines), 10):  # 10% of rows bad: more than max_bad_fraction
        lines[i] = "x"
    path.write_text("\n".join(lines) + "\n")
    data = load_task(root, task, use_cache=False)
    (msg,) = [str(i) for i in data.issues if i.path.endswith(f"{names[0]}.txt")]
    assert msg.count("[") == 1 and msg.endswith("[skipped]") and "first at line 1" in msg


def test_an_overlap_names_every_line_it_overlaps():
    labels, issues = parse_transcription("t.txt", "1 10 G1\n11 20 G2\n5 15 G3\n", 30)
    (issue,) = issues
    assert issue.line == 3 and "overlaps lines 1, 2 on 11 frames" in issue.message


def test_a_binary_transcription_is_summarised():
    text = bytes(range(256)).decode("latin-1") * 4 + "\n" + "\n".join("\x00\x01\x02 junk" for _ in range(30))
    labels, issues = parse_transcription("t.txt", text, 50)
    (issue,) = issues
    assert "lines unreadable" in issue.message and "first at line 1" in issue.message and not labels.any()


@pytest.mark.slow
def test_a_refused_run_leaves_every_file_of_its_folder_as_it_was(tmp_path):
    """Refused at each check (a finished run, a resume of another configuration, a folder in use): every file
    of the run folder, Hydra's .hydra/ and config.yaml included, is byte-identical afterwards."""
    import os

    from tests.conftest import TINY

    run = tmp_path / "run"
    args = ["train.py", *TINY, "task=gesture_pred", "+experiment=window_pred", "model.N=1", "trainer.max_epochs=1",
            "trainer.limit_train_batches=2", "trainer.limit_test_batches=1", "trainer.enable_progress_bar=false",
            f"hydra.run.dir={run}"]
    assert run_python(args).returncode == 0 and (run / ".hydra" / "overrides.yaml").is_file()

    def files():
        return {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file()}

    def refused(extra, why):
        before = files()
        r = run_python([*args, *extra])
        assert r.returncode == 2 and why in r.stderr, r.stderr[-500:]
        assert files() == before

    refused([], "holds a finished run")
    (run / "metrics.json").unlink()  # as if stopped: its checkpoint kept
    refused(["data.arm=psm", "ckpt_path=last"], "arm: 'mtm' there, 'psm' here")
    (run / ".lock").write_text(str(os.getpid()))  # this live process holds it
    refused(["ckpt_path=last"], "in use by a live run")
