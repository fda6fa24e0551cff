"""Re-testing finished runs: the same options give the run's own metrics; test-time options change decoding."""

import json

import pytest
import torch

import surgformer.run as training
from surgformer.evaluate import evaluate_run, folder_name, main
from surgformer.models import ConfigError
from surgformer.report import aggregate, collect
from tests.conftest import TINY, compose_cfg

pytestmark = pytest.mark.slow  # every test here trains models first

ONE = ["trainer.max_epochs=1", "trainer.limit_train_batches=5", "trainer.enable_progress_bar=false"]


@pytest.fixture(scope="module")
def recog_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("recog")
    # autoregressive: the decoder whose test-time options (beam, start) evaluate can change
    training.train(compose_cfg(*TINY, *ONE, "task=gesture_recog", "+experiment=window_recog",
                               "task.options.decoder=autoregressive",
                               "model.d_ff=32", output_dir=d))
    return d


def test_evaluating_again_reproduces_the_runs_metrics(recog_run, tmp_path):
    rec = evaluate_run(recog_run, tmp_path / "again", {})
    original = json.loads((recog_run / "metrics.json").read_text())["metrics"]
    assert rec["metrics"] == pytest.approx(original)


def test_test_time_options_change_decoding_only(recog_run, tmp_path):
    main([str(recog_run), "--out", str(tmp_path / "ev"), "beam=3", "start=zeros"])
    (job,) = (tmp_path / "ev").glob("*/metrics.json")
    rec = json.loads(job.read_text())
    original = json.loads((recog_run / "metrics.json").read_text())["metrics"]
    assert rec["test_options"] == {"beam": "3", "start": "zeros"}
    assert (job.parent / "config.yaml").read_text() == (recog_run / "config.yaml").read_text()  # for reports
    assert rec["metrics"]["test/acc_teacher_forced"] == pytest.approx(original["test/acc_teacher_forced"])
    (row,) = aggregate(collect(tmp_path / "ev"))
    assert "test.beam=3" in row["config"] and "test.start=zeros" in row["config"]


def test_options_that_need_training_are_refused(recog_run, tmp_path):
    with pytest.raises(ConfigError, match="needs training"):
        evaluate_run(recog_run, tmp_path / "x", {"start": "learned"})
    with pytest.raises(ConfigError, match="only"):
        evaluate_run(recog_run, tmp_path / "y", {"decoder": "parallel"})


def test_options_are_chosen_on_the_validation_trials_not_the_test_user(recog_run, tmp_path):
    rec = evaluate_run(recog_run, tmp_path / "val", {}, split="val")
    original = json.loads((recog_run / "metrics.json").read_text())
    assert rec["evaluated_on"] == "val" and not any(k.startswith("test/") for k in rec["metrics"])
    # the same number the run's last validation epoch recorded: the validation trials, not the test user's
    assert rec["metrics"]["val/acc"] == pytest.approx(original["validation"]["val/acc"], abs=1e-6)
    assert "val/trial/segmental_mean" in rec["metrics"] and "val/trial/online/edit" in rec["metrics"]


def test_last_ckpt_is_the_final_epoch_so_re_testing_reproduces_a_run_with_validation(tmp_path):
    d = tmp_path / "pred"
    training.train(compose_cfg(*TINY, "+experiment=window_pred", "model.N=1", "trainer.max_epochs=3",
                               "trainer.limit_train_batches=5", "trainer.enable_progress_bar=false", "cv.val_frac=0.2",
                               # "best" = the lowest validation accuracy: an early epoch, so best and last differ
                               "task.monitor_mode=min", output_dir=d))
    last = torch.load(d / "checkpoints" / "last.ckpt", weights_only=True)
    assert last["epoch"] == 2 and (d / "checkpoints" / "best.ckpt").is_file()  # not the best epoch's copy
    rec = evaluate_run(d, tmp_path / "again", {})
    assert rec["metrics"] == pytest.approx(json.loads((d / "metrics.json").read_text())["metrics"])


def test_a_long_run_name_with_options_stays_one_folder_a_file_system_can_hold():
    """A long hydra job name plus test options (it crashed with 'File name too long'): cut and ended by a hash
    (as sweep job folders are), so every run and set of options still gets its own folder."""
    run = "cv.fold=B," + ",".join(f"data.option_{i}=value_{i}" for i in range(10))
    options = {"pace_prior_s": "16", "grammar_weight": "3", "change_temperature": "3", "switch_margin": "0.95"}
    assert folder_name("cv.fold=B", {"grammar_weight": "3"}) == "cv.fold=B,test.grammar_weight=3"  # short: as it was
    long = folder_name(run, options)
    assert len(long.encode()) <= 255 and long.startswith(run)
    assert long != folder_name(run, {**options, "change_temperature": "2"})
    assert long != folder_name(run.replace("cv.fold=B", "cv.fold=C"), options)
