"""train(cfg) end to end on tiny synthetic configs (compose API, tmp_path)."""

import contextlib
import json

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import surgformer.run as training
from surgformer.errors import ConfigError
from tests.conftest import TINY, WINDOW, compose_cfg, run_python

FAST = ["trainer.enable_progress_bar=false", "optim.warmup=100"]


def _cfg(tmp_path, *overrides):
    return compose_cfg(*TINY, *FAST, *overrides, output_dir=tmp_path)


def _metrics(path):
    return json.loads((path / "metrics.json").read_text())


@pytest.mark.parametrize("task, extra", [
    ("gesture_recog", ["trainer.max_epochs=1", "+experiment=window_recog", "trainer.limit_train_batches=20",
                       "task.options.decoder=autoregressive"]),
    ("gesture_pred", ["trainer.max_epochs=2", "+experiment=window_pred", "model.N=1"]),
    ("traj_pred", ["trainer.max_epochs=2", "+experiment=window_traj"]),
    ("gesture_recog", ["trainer.max_epochs=1", "data.hz=30", "trainer.limit_train_batches=20", "model=tcn"]),
    ("gesture_pred", ["trainer.max_epochs=2", "model=bilstm"]),  # choosing a model is enough (no augment error)
])
@pytest.mark.slow
def test_run_directory(tmp_path, task, extra):
    value = training.train(_cfg(tmp_path, f"task={task}", *extra))
    rec = _metrics(tmp_path)
    metric = {"traj_pred": "test/fde"}.get(task, "test/acc")  # trajectory sweeps optimise FDE (issue 13)
    assert value == rec["metrics"][metric]
    assert rec["task"] == task and rec["data_task"] == "Suturing" and rec["fold"] == "B"
    assert rec["arm"] == ("psm" if task == "traj_pred" else "mtm")
    assert rec["hz"] == (30 if task == "gesture_recog" else 10)
    assert rec["windows"]["train"] > 0 and rec["windows"]["test"] > 0 and rec["wall_time_s"] > 0
    assert rec["epochs"] == int(extra[0].split("=")[1])
    if task == "traj_pred":
        for name in ("rmse", "mae"):
            assert {f"test/{name}_{a}{arm}" for a in "xyzd" for arm in (1, 2)} <= set(rec["metrics"])
        assert "baseline/constant_velocity/mae_d" in rec["metrics"]
        by = {k.split("/")[2] for k in rec["metrics"] if k.startswith("test/by_gesture/")}
        assert by and all(f"baseline/by_gesture/{g}/constant_position/mae_d" in rec["metrics"] for g in by)
        assert sum(rec["metrics"][f"test/by_gesture/{g}/windows"] for g in by) == rec["windows"]["test"]
        assert (tmp_path / "plots" / "traj_pred_errors_by_gesture.png").is_file()
    else:
        assert 0 <= rec["metrics"]["test/acc"] <= 1 and "baseline/majority/acc" in rec["metrics"]
        for mode in ("online", "offline"):
            assert {f"test/trial/{mode}/{k}" for k in ("frame_acc", "edit", "f1@10", "f1@25", "f1@50")} <= \
                set(rec["metrics"])
        trials = json.loads((tmp_path / "trials.json").read_text())
        assert trials and len(list((tmp_path / "plots").glob(f"{task}_*.png"))) == len(trials)
    if task == "gesture_recog":  # teacher forcing exists only for the autoregressive Transformer
        assert ("test/acc_teacher_forced" in rec["metrics"]) == ("task.options.decoder=autoregressive" in extra)
    assert (tmp_path / "config.yaml").is_file()
    assert {p.name for p in (tmp_path / "checkpoints").iterdir()} >= {"last.ckpt", "best.ckpt"}
    assert list((tmp_path / "plots").glob(f"{task}_Suturing_B*.png"))
    # Lightning and the figure writer may use separate event files: read each one
    scalars, images, hparams = set(), set(), set()
    for f in (tmp_path / "tb").glob("events.out.tfevents.*"):
        ea = EventAccumulator(str(f), size_guidance={"images": 0})
        ea.Reload()
        scalars |= set(ea.Tags()["scalars"])
        images |= set(ea.Tags()["images"])
        with contextlib.suppress(KeyError):  # a file without the hparams plugin
            hparams |= set(ea.PluginTagToContent("hparams"))
    assert metric in scalars and "train/lr" in scalars and images
    assert "_hparams_/session_start_info" in hparams  # runs comparable side by side


def test_batches_and_outputs_have_spec_shapes(tmp_path):
    for task, d_enc, d_dec, d_out, t in (("gesture_recog", 38, 16, 16, 30), ("gesture_pred", 38, 16, 16, 10),
                                         ("traj_pred", 54, 22, 6, 10)):
        window = [f"+experiment={WINDOW[task]}"]  # the one-second-window models
        module, dm = training.build(_cfg(tmp_path, f"task={task}", *window), 0)
        batch = next(iter(dm.train_dataloader()))
        assert batch["k"].shape == (64, t, 38)
        assert module.net.d_enc == d_enc and module.net.d_dec == d_dec and module.net.d_out == d_out
        if task == "gesture_recog":
            out = module.net(batch["k"], module.teacher_input(batch))
            assert module.net.generate(batch["k"], module.start_vector(64)).shape == (64, t, 16)
        else:
            out = module.forward_batch(batch)
            assert batch["g_fut"].shape == (64, t)
        assert out.shape == (64, t, d_out)
        assert module.loss(batch).ndim == 0


@pytest.mark.slow
def test_shuffled_labels_score_at_chance_while_real_ones_learn(tmp_path, monkeypatch):
    # 3 trials a user: about 800 test windows, enough that chance is a narrow band (measured: 0.74 learnt, the
    # shuffled labels' 0.287 the most frequent class's to the third digit)
    args = ["task=gesture_pred", "+experiment=window_pred", "model.N=1", "trainer.max_epochs=1", "cv.val_frac=0",
            "data.synthetic.trials_per_user=3", "data.synthetic.max_seconds=20"]
    real = _metrics(_run(tmp_path / "real", args))["metrics"]
    build = training.build

    def shuffled_build(cfg, seed):
        module, dm = build(cfg, seed)
        train = dm.sets["train"]
        train.labels = train.labels[torch.randperm(len(train.labels), generator=torch.Generator().manual_seed(0))]
        return module, dm

    monkeypatch.setattr(training, "build", shuffled_build)
    broken = _metrics(_run(tmp_path / "broken", args))["metrics"]
    # chance: the best any input-blind predictor can do is the test set's most frequent class
    _, dm = build(_cfg(tmp_path / "probe", *args), 0)
    fut = dm.sets["test"].__getitems__(list(range(len(dm.sets["test"]))))["g_fut"]
    best_constant = torch.bincount(fut.flatten()).max().item() / fut.numel()
    assert real["test/acc"] > best_constant + 0.3
    assert broken["test/acc"] < best_constant + 0.03


def _run(path, args):
    training.train(_cfg(path, *args))
    return path


def test_resume_without_checkpoint_is_clear(tmp_path):
    with pytest.raises(ConfigError, match="hydra.run.dir"):
        training.train(_cfg(tmp_path, "ckpt_path=last", "trainer.max_epochs=1"))


@pytest.mark.slow
def test_optimized_metric_must_exist(tmp_path):
    with pytest.raises(ConfigError, match="optimized_metric is not set"):
        training.train(_cfg(tmp_path, "optimized_metric=null"))
    with pytest.raises(ConfigError, match="not a test metric.*test/acc"):
        training.train(_cfg(tmp_path, "+experiment=window_pred", "optimized_metric=test/nope", "trainer.max_epochs=1",
                            "trainer.limit_train_batches=1", "trainer.limit_test_batches=1"))


def test_invalid_heads_fail_before_any_data_is_read(tmp_path, monkeypatch):
    monkeypatch.setattr("surgformer.data.datamodule.load_data", lambda *a, **k: pytest.fail("data was read"))
    with pytest.raises(ConfigError, match="h_enc=5 must divide its model width 38"):
        training.train(_cfg(tmp_path, "task=gesture_pred", "+experiment=window_pred", "model.h_enc=5"))


@pytest.mark.slow
def test_seed_none_is_random_and_recorded(tmp_path):
    one = ["+experiment=window_pred", "model.N=1", "trainer.max_epochs=1", "trainer.limit_train_batches=2",
           "trainer.limit_test_batches=2", "seed=null"]
    a = _metrics(_run(tmp_path / "a", one))["seed"]
    b = _metrics(_run(tmp_path / "b", one))["seed"]
    assert isinstance(a, int) and a != b


@pytest.mark.slow
def test_cli_run_and_multirun(tmp_path):
    common = [*TINY, *FAST, "task=gesture_pred", "+experiment=window_pred", "trainer.max_epochs=1",
              "trainer.limit_train_batches=3", "trainer.limit_test_batches=2", "data.synthetic.max_seconds=6"]
    r = run_python(["train.py", "-m", "model.N=1,2", f"hydra.sweep.dir={tmp_path}/sweep", *common])
    assert r.returncode == 0, r.stderr[-3000:]
    jobs = sorted(p.parent.name for p in (tmp_path / "sweep").glob("*/metrics.json"))
    assert len(jobs) == 2 and all("model.N=" in j and "task=gesture_pred" in j for j in jobs)
    seeds = {json.loads((tmp_path / "sweep" / j / "metrics.json").read_text())["seed"] for j in jobs}
    assert seeds == {42}
