"""The cascade: each stage's decoder input is the previous stage's estimate, never the test ground truth."""

import json

import pytest
import torch

import surgformer.run as training
from surgformer.cascade import cascade_fold
from surgformer.data.datamodule import WindowDataModule
from surgformer.regimes import make_module
from tests.conftest import WINDOW, compose_cfg

SYN = {"users": "BCD", "trials_per_user": 2, "max_seconds": 8.0}


PAPER = {"gesture_recog": {"decoder": "autoregressive", "start": "random", "beam": 1},  # each task's paper recipe
         "gesture_pred": {"hold_prior": False}, "traj_pred": {"relative": False, "damped": False}}


def _stage(cls, hz, **model):
    torch.manual_seed(0)
    m = make_module(cls, model={"N": 1, "d_ff": 16, **model}, hz=hz, arm="psm", options=PAPER[cls]).eval()
    dm = WindowDataModule(m.spec, task="Suturing", arm="psm", hz=hz, synthetic=SYN,
                          cv={"name": "louo", "fold": "B", "val_frac": 0.0})
    dm.setup()
    m.set_normalization(dm.feat_norm, dm.pos_norm)
    return m, dm


def _set_test_labels(dm, new_labels):
    """Overwrite the ground truth of the test trials (every dataset shares one label tensor)."""
    ds = dm.sets["test"]
    frames = torch.from_numpy(dm.seqs.covered(dm.split.test, dm.spec.span))
    ds.labels[frames] = new_labels(ds.labels[frames])


@pytest.mark.slow
def test_cascade_outputs_do_not_depend_on_test_ground_truth():
    recog, dm_r = _stage("gesture_recog", 30, h_enc=1, h_dec=1)
    pred, dm_p = _stage("gesture_pred", 10, h_dec=4)
    traj, dm_t = _stage("traj_pred", 10, h_enc=6, h_dec=11)
    metrics, out = cascade_fold(recog, pred, traj, dm_r, dm_p, dm_t)
    assert {"recog/end_to_end/acc", "recog/teacher_forced/acc", "pred/gt_fed/acc", "pred/estimate_fed/acc",
            "traj/gt_fed/mae_d", "traj/estimate_fed/mae_d"} <= set(metrics)
    assert metrics["pred/windows"] > 0 and metrics["traj/windows"] == metrics["pred/windows"]
    # a window at the trial start has no recogniser estimate yet: fewer cascade windows than test windows
    assert metrics["pred/windows"] < len(dm_p.split.test)

    for dm in (dm_r, dm_p, dm_t):
        _set_test_labels(dm, lambda y: (y + 5) % 16)
    metrics2, out2 = cascade_fold(recog, pred, traj, dm_r, dm_p, dm_t)
    assert torch.equal(out2["pred"], out["pred"]) and torch.equal(out2["traj"], out["traj"])
    assert metrics2["traj/gt_fed/mae_d"] != metrics["traj/gt_fed/mae_d"]  # the ground-truth-fed row did change


@pytest.mark.slow
def test_cascade_cli_from_louo_sweeps(tmp_path, capsys):
    # the folders a LOUO sweep writes, trained in this process (sweeps themselves are tested in test_sweeps)
    base = ["data.synthetic.users=BC", "data.synthetic.trials_per_user=2", "data.synthetic.max_seconds=8",
            "data.arm=psm", "model.N=1", "trainer.max_epochs=1", "trainer.limit_train_batches=2",
            "trainer.enable_progress_bar=false"]
    for task in ("gesture_recog", "gesture_pred", "traj_pred"):
        # an autoregressive recogniser, so the cascade's test-time decoding options below apply
        extra = [f"+experiment={WINDOW[task]}"]
        if task == "gesture_recog":
            extra.append("task.options.decoder=autoregressive")
        for fold in "BC":
            training.train(compose_cfg(*base, f"task={task}", f"cv.fold={fold}", *extra,
                                       output_dir=tmp_path / task / f"cv.fold={fold}"))
    from surgformer import cascade
    from surgformer.config import run_cli  # what `python -m surgformer.cascade` runs

    assert run_cli(cascade.main, ["--recog", str(tmp_path / "gesture_recog"), "--pred", str(tmp_path / "gesture_pred"),
                                  "--traj", str(tmp_path / "traj_pred"), "--out", str(tmp_path / "cascade"), "beam=2",
                                  "start=zeros"]) == 0
    folds = {p.parent.name: json.loads(p.read_text()) for p in (tmp_path / "cascade").glob("*/metrics.json")}
    assert set(folds) == {"cv.fold=B", "cv.fold=C"}
    assert all(f["recognizer_options"] == {"beam": "2", "start": "zeros"} for f in folds.values())
    report = (tmp_path / "cascade" / "report.md").read_text()
    mean = sum(f["metrics"]["pred/estimate_fed/acc"] for f in folds.values()) / 2
    assert f"| pred/estimate_fed/acc | {mean:.4f} |" in report
    # a window predictor has no test-time options: asking for one is an error that names it
    capsys.readouterr()
    assert run_cli(cascade.main, ["--recog", str(tmp_path / "gesture_recog"), "--pred", str(tmp_path / "gesture_pred"),
                                  "--out", str(tmp_path / "cascade2"), "--pred-options", "switch_margin=0.5"]) == 2
    assert "switch_margin changes the whole-trial predictors' duration head, not a window model's" in \
        capsys.readouterr().err
    assert run_cli(cascade.main, ["--recog", str(tmp_path / "gesture_recog"), "--pred", str(tmp_path / "gesture_pred"),
                                  "--traj", str(tmp_path / "traj_pred"), "--out", str(tmp_path / "cascade3"),
                                  "--traj-options", "hypotheses=cover"]) == 2
    assert "hypotheses changes the whole-trial trajectory models, not a window model" in capsys.readouterr().err
    # the stage table names the runs' horizon (1 s here; 2 s for a 2 s sweep)
    assert "| prediction 1 s ahead, accuracy |" in (tmp_path / "cascade" / "cascade.md").read_text()
    record = {"fold": "B", "metrics": {**folds["cv.fold=B"]["metrics"], "pred/horizon_s": 2.0}}
    assert "| prediction 2 s ahead, accuracy |" in cascade.stage_table([record])
    # paired over the folds against the baselines fed the same: the end-to-end row by hand
    from surgformer.report.paired import describe, paired

    est = {f["fold"]: f["metrics"] for f in folds.values()}
    want = paired({k: m["pred/estimate_fed/baseline/previous_gesture/acc"] for k, m in est.items()},
                  {k: m["pred/estimate_fed/acc"] for k, m in est.items()})
    text = (tmp_path / "cascade" / "cascade.md").read_text()
    assert f"| test/acc | previous_gesture | {describe(want)} |" in text.split("**estimate fed**")[1]


@pytest.mark.slow
@pytest.mark.parametrize("modes", [1, 3])
def test_whole_trial_cascade_outputs_do_not_depend_on_test_ground_truth(modes):
    from surgformer.data.datamodule import TrialDataModule

    small = {"name": "mstcn", "stages": 2, "layers": 4, "width": 16, "dropout": 0.0}

    def stage(cls, **options):
        torch.manual_seed(0)
        m = make_module(cls, model=small, hz=10, arm="psm", **options).eval()
        dm = TrialDataModule(m.spec, task="Suturing", arm="psm", hz=10, synthetic=SYN,
                             cv={"name": "louo", "fold": "B", "val_frac": 0.0})
        dm.setup()
        m.fit_to(dm)
        return m, dm

    (recog, dm_r), (pred, dm_p) = stage("gesture_recog"), stage("gesture_pred", head="duration")
    traj, dm_t = stage("traj_pred", relative=True, damped=True, modes=modes, point="mode", hypotheses="top")
    metrics, out = cascade_fold(recog, pred, traj, dm_r, dm_p, dm_t)
    # an online whole-trial recogniser labels every frame: every test window has estimates
    assert metrics["pred/windows"] == len(dm_p.split.test) == metrics["traj/windows"]
    assert {"pred/baseline/hold_estimate/acc", "traj/estimate_fed/fde", "traj/gt_fed/ade"} <= set(metrics)
    base = traj.baselines(dm_t)  # on the same (all) test windows: the trajectory run's own trivial baselines
    for name in ("constant_position", "damped_velocity"):
        for k in ("fde", "mae_d"):
            assert metrics[f"traj/baseline/{name}/{k}"] == pytest.approx(base[f"baseline/{name}/{k}"], rel=1e-5)
    mixture = [f"traj/{fed}/{k}" for fed in ("gt_fed", "estimate_fed")
               for k in ("min_fde@3", "min_ade@3", "endpoint_nll", "coverage@50", "coverage@90")]
    if modes == 3:  # the mixtures end to end, beside the uncertain baselines of the run's own test windows
        for k in ("damped_velocity_3/min_fde@3", "damped_velocity_gaussian/endpoint_nll",
                  "damped_velocity_gaussian/coverage@90"):
            assert metrics[f"traj/baseline/{k}"] == pytest.approx(base[f"baseline/{k}"], rel=1e-4)
        for fed in ("gt_fed", "estimate_fed"):
            assert metrics[f"traj/{fed}/min_fde@3"] <= metrics[f"traj/{fed}/fde"] + 1e-6
            assert 0 <= metrics[f"traj/{fed}/coverage@50"] <= metrics[f"traj/{fed}/coverage@90"] <= 1
    else:
        assert not set(mixture) & set(metrics)
    for dm in (dm_r, dm_p, dm_t):
        dm.seqs.labels[:] = (dm.seqs.labels + 5) % 16  # every trial's ground truth changed
        for tr in dm.data.trials:
            tr.labels[:] = (tr.labels + 5) % 16
    metrics2, out2 = cascade_fold(recog, pred, traj, dm_r, dm_p, dm_t)
    assert torch.equal(out2["pred"], out["pred"]) and torch.equal(out2["traj"], out["traj"])
    assert metrics2["traj/gt_fed/fde"] != metrics["traj/gt_fed/fde"]  # the ground-truth-fed row did change
    for k in mixture[5:] if modes == 3 else ():  # the positions scored are the same; the labels fed are not
        assert metrics2[k] == metrics[k], k
    if modes == 3:
        assert metrics2["traj/gt_fed/endpoint_nll"] != metrics["traj/gt_fed/endpoint_nll"]


def test_forecast_rows_fed_a_perfect_recogniser_equal_the_ground_truth_fed_ones(monkeypatch):
    """What comes next and when, end to end: fed labels equal to the truth, every estimate-fed figure (model and
    baselines) is the ground-truth-fed one; the ground-truth-fed baselines are the predictor's own."""
    from surgformer import cascade
    from surgformer.data.datamodule import TrialDataModule

    torch.manual_seed(0)
    small = {"name": "mstcn", "stages": 2, "layers": 4, "width": 16, "dropout": 0.0}
    pred = make_module("gesture_pred", model=small, hz=10, arm="psm", head="duration").eval()
    dm = TrialDataModule(pred.spec, task="Suturing", arm="psm", hz=10, synthetic=SYN,
                         cv={"name": "louo", "fold": "B", "val_frac": 0.0})
    dm.setup()
    pred.fit_to(dm)
    monkeypatch.setattr(cascade, "recognise", lambda recog, dm_r: (
        {t: dm_r.data.trials[t].labels for t in dm_r.trial_split.test}, {}))
    metrics, _ = cascade_fold(None, pred, None, dm, dm)
    keys = [k.removeprefix("pred/gt_fed/") for k in metrics if k.startswith("pred/gt_fed/") and k != "pred/gt_fed/acc"]
    assert {"change/acc", "next/acc", "time_to_change/mae_s", "change_prob/ece", "baseline/grammar/next/acc",
            "baseline/survival/time_to_change/mae_s"} <= set(keys)
    for k in keys:
        assert metrics[f"pred/estimate_fed/{k}"] == pytest.approx(metrics[f"pred/gt_fed/{k}"], abs=1e-9), k
    own = pred.baselines(dm)  # every test window has an estimate here: the same windows as the run's own
    for k in ("grammar/next/acc", "survival/time_to_change/mae_s", "previous_gesture/change/acc"):
        assert metrics[f"pred/gt_fed/baseline/{k}"] == pytest.approx(own[f"baseline/{k}"], abs=1e-9)
