"""Multiruns: LOUO over the users present, reports, failures, re-runs, grid search, launchers."""

import csv
import json
import math
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from surgformer.checkpoints import finished_runs, load_run
from surgformer.config import job_dir, unique_dir
from surgformer.report import Job, aggregate, collect, write_report
from tests.conftest import REPO, compose_cfg, run_python

TINY = ["data.synthetic.users=BCD", "data.synthetic.trials_per_user=2", "data.synthetic.max_seconds=6",
        "task=gesture_pred", "model=transformer", "data.features=group", "model.N=1", "trainer.max_epochs=1",
        "trainer.limit_train_batches=3",
        "trainer.enable_progress_bar=false", "optim.warmup=10"]


def _sweep(tmp_path: Path, *args: str, name: str = "sweep", rc: int = 0) -> Path:
    sweep = tmp_path / name
    r = run_python([REPO / "train.py", "-m", *TINY, *args, f"hydra.sweep.dir={sweep}"], cwd=tmp_path)
    assert r.returncode == rc, r.stderr[-4000:]
    return sweep


def _records(sweep: Path) -> dict[str, dict]:
    return {p.parent.name: json.loads(p.read_text()) for p in sweep.glob("*/metrics.json")}


@pytest.mark.slow
def test_louo_multirun_report_means_equal_fold_means_and_reruns_train_nothing(tmp_path):
    sweep = tmp_path / "sweep"  # two jobs at a time, as a user runs a LOUO on two cores
    r = run_python([REPO / "train.py", "-m", *TINY, "sweep=louo", "model.d_ff=16,32", "hydra/launcher=joblib",
                    "hydra.launcher.n_jobs=2", f"hydra.sweep.dir={sweep}"], cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    _a_console_a_person_can_follow(r, sweep)
    records = _records(sweep)
    assert len(records) == 6  # users B, C, D (what the data holds) x 2 configurations
    assert all("cv.fold=" in name and "model.d_ff=" in name for name in records)
    rows = {r["config"]: r for r in aggregate(collect(sweep))}
    assert len(rows) == 2
    for config, row in rows.items():
        ff = config.split("model.d_ff=")[1].split(",")[0]
        folds = [r for n, r in records.items() if f"model.d_ff={ff}," in n + ","]
        assert row["n_folds"] == 3 and row["folds"] == ["B", "C", "D"]
        for metric in ("test/acc", "baseline/previous_gesture/acc"):
            values = [r["metrics"][metric] for r in folds]
            assert row["mean"][metric] == pytest.approx(sum(values) / 3)
            m = sum(values) / 3
            assert row["std"][metric] == pytest.approx(math.sqrt(sum((v - m) ** 2 for v in values) / 2))
    report = (sweep / "report.md").read_text()
    assert "3 fold(s): B, C, D" in report and "6 done, 0 failed, 0 skipped, 0 missing" in report
    side = report.split("## Side by side: gesture_pred")[1].split("\n## ")[0]
    # one line per configuration, named by the overrides that differ (issue 15.3), the shared ones stated once
    shared = side.split("Shared by every row: `")[1].split("`")[0]
    assert "sweep=louo" in shared and "model.d_ff" not in shared
    for config, row in rows.items():  # means over folds
        ff = config.split("model.d_ff=")[1].split(",")[0]
        line = next(ln for ln in side.splitlines() if ln.startswith(f"| model.d_ff={ff} |"))
        assert f"{row['mean']['test/acc']:.4f} ± {row['std']['test/acc']:.4f}" in line
        assert f"{row['mean']['test/trial/online/edit']:.4f}" in line
    with open(sweep / "report.csv") as f:
        assert len(list(csv.DictReader(f))) == 2
    # TensorBoard run names say what they are
    assert all((sweep / n / "tb").is_dir() for n in records)

    again = _sweep(tmp_path, "sweep=louo", "model.d_ff=16,32", name="again")
    reused = _records(again)
    assert len(reused) == 6 and all("reused_from" in r for r in reused.values())
    assert not list(again.glob("*/checkpoints"))  # nothing trained
    assert {n: r["metrics"] for n, r in reused.items()} == {n: r["metrics"] for n, r in records.items()}
    # evaluate and the cascade find a reused job's model in the job it reused, and count each run once
    assert sorted(p.name for p in finished_runs(again)) == sorted(reused)
    assert sorted(p.name for p in finished_runs(tmp_path)) == sorted(records)  # both sweeps: the originals
    module, rec, _ = load_run(again / next(iter(reused)))
    assert "reused_from" not in rec and module.NAME == "gesture_pred"  # loaded from the original


@pytest.mark.slow
def test_failing_and_invalid_jobs_are_listed_not_averaged(tmp_path):
    # a failed job makes the multirun exit 1 once the report is written (issue 14.11)
    sweep = _sweep(tmp_path, "cv.fold=B", "data.hz=10,7", "model.h_enc=1,5", rc=1)
    report = (sweep / "report.md").read_text()
    assert "1 done, 1 failed, 2 skipped, 0 missing" in report
    failed = json.loads(next(sweep.glob("*data.hz=7,*model.h_enc=1,*/failed.json")).read_text())
    assert "must divide the recording rate" in failed["error"]
    assert "- failed: `" in report and "data.hz=7" in report
    assert report.count("- skipped: `") == 2 and "h_enc=5 must divide its model width 38" in report
    (row,) = aggregate(collect(sweep))
    assert row["n_folds"] == 1


def test_missing_jobs_are_listed(tmp_path):
    sweep = tmp_path / "s"
    done = sweep / "cv.fold=B"
    (done / ".hydra").mkdir(parents=True)
    (done / ".hydra" / "overrides.yaml").write_text("- cv.fold=B\n")
    rec = {"task": "gesture_pred", "arm": "mtm", "data_task": "Suturing", "data_root": "synthetic", "fold": "B",
           "metrics": {"test/acc": 0.5}}
    (done / "metrics.json").write_text(json.dumps(rec))
    killed = sweep / "cv.fold=C"
    (killed / ".hydra").mkdir(parents=True)
    (killed / ".hydra" / "overrides.yaml").write_text("- cv.fold=C\n")
    (sweep / "expected_jobs.json").write_text(json.dumps([{"cv.fold": f} for f in "BCD"]))
    jobs = collect(sweep)
    assert sorted((j.status, j.overrides["cv.fold"]) for j in jobs) == [("done", "B"), ("missing", "C"),
                                                                       ("missing", "D")]
    md, _ = write_report(sweep)
    text = md.read_text()
    assert "1 done, 0 failed, 0 skipped, 2 missing" in text and "cv.fold=D" in text
    assert Job("x", "done", {"cv.fold": "B", "model.N": "2"}).config == "model.N=2"


def test_sweep_folders_never_collide(tmp_path):
    base = str(tmp_path / "multirun" / "2026-01-01_00-00-00")
    first, second = unique_dir(base), unique_dir(base)
    assert first != second and Path(first).is_dir() and Path(second).is_dir()


def test_job_folder_names_stay_one_level_and_short():
    assert job_dir("cv.fold=B,data.root=/data/JIGSAWS") == "cv.fold=B,data.root=_data_JIGSAWS"
    long_a, long_b = "model.N=1," + "x" * 300, "model.N=2," + "x" * 300
    assert len(job_dir(long_a)) < 200 and job_dir(long_a) != job_dir(long_b)
    assert job_dir("") == "defaults"


def test_grid_search_space_is_the_divisors_of_each_tasks_widths():
    for task, h_enc, h_dec in (("gesture_pred", "1,2,19,38", "1,2,4,8,16"),
                               ("traj_pred", "1,2,3,6,9,18,27,54", "1,2,11,22")):
        from hydra import compose, initialize_config_dir

        with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
            cfg = compose("train", overrides=["sweep=grid", f"task={task}"], return_hydra_config=True)
        params = OmegaConf.to_container(cfg.hydra.sweeper.params, resolve=True)
        assert params == {"model.N": "1,2,4", "model.h_enc": h_enc, "model.h_dec": h_dec}
        assert cfg.cv.name == "holdout"
    assert compose_cfg("sweep=optuna").cv.name == "holdout"


@pytest.mark.slow
def test_grid_search_skips_invalid_heads_and_names_the_best(tmp_path):
    # a command-line list replaces the grid's own for that key
    sweep = _sweep(tmp_path, "sweep=grid", "model.N=1", "model.h_enc=1,5", "model.h_dec=2,4")
    report = (sweep / "report.md").read_text()
    assert "2 done, 0 failed, 2 skipped" in report and "Best configuration by test/acc" in report
    assert "optimistic" in report


@pytest.mark.slow
def test_submitit_local_runs_a_sweep(tmp_path):
    sweep = _sweep(tmp_path, "hydra/launcher=local", "cv.fold=B", "model.d_ff=16")  # each job its own interpreter
    assert len(_records(sweep)) == 1
    assert (sweep / ".submitit").is_dir() and "1 done" in (sweep / "report.md").read_text()


@pytest.mark.slow
def test_optuna_sweeper_runs(tmp_path):
    sweep = _sweep(tmp_path, "sweep=optuna", "hydra.sweeper.n_trials=2", "model.N=1")  # N fixed, the heads searched
    assert len(_records(sweep)) == 2 and (sweep / "optimization_results.yaml").is_file()


@pytest.mark.slow
def test_ddp_jobs_in_a_sweep_write_one_folder_each(tmp_path):
    """Each job runs 2 DDP ranks; rank 1 must run that job in its folder, not the sweep again elsewhere (one job
    shows it: a second sweep would launch again and write a second folder). Lightning starts rank 1 as `python
    train.py ...`, a fresh interpreter: the suite's check of train.py's own imports."""
    r = run_python([REPO / "train.py", "-m", *TINY, "cv.fold=B", "trainer.accelerator=cpu", "trainer.devices=2",
                    "trainer.strategy=ddp"], cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-4000:]
    assert (r.stdout + r.stderr).count("Launching 1 jobs") == 1
    (sweep,) = (tmp_path / "multirun").iterdir()
    jobs = sorted(p.name for p in sweep.iterdir() if p.is_dir() and not p.name.startswith("."))
    assert len(jobs) == 1 and jobs[0].startswith("cv.fold=B,")
    assert len(_records(sweep)) == 1 and "1 done" in (sweep / "report.md").read_text()
    assert not (tmp_path / "outputs").exists()


@pytest.mark.slow
def test_loso_multirun_sweeps_the_trial_numbers_present(tmp_path):
    sweep = _sweep(tmp_path, "sweep=loso")  # 3 users x 2 trials: trial numbers 1 and 2
    recs = _records(sweep)
    assert sorted(r["fold"] for r in recs.values()) == ["1", "2"]
    for r in recs.values():
        assert r["cv"] == "loso" and r["split"].startswith(f"LOSO: test trial {r['fold']} of every user (3 trials)")
    assert "| 2 |" in (sweep / "report.md").read_text()  # one configuration, 2 folds


PAPER_SETTINGS = {  # docs/design.md's table: task, arm, rate, N, h_enc, h_dec, epochs
    "recog_mtm": ("gesture_recog", "mtm", 30, 1, 1, 1, 15), "recog_psm": ("gesture_recog", "psm", 30, 1, 1, 1, 15),
    "pred_mtm": ("gesture_pred", "mtm", 10, 4, 1, 4, 40), "pred_psm": ("gesture_pred", "psm", 10, 4, 1, 4, 40),
    "traj_psm": ("traj_pred", "psm", 10, 1, 6, 11, 50),
}


@pytest.mark.parametrize("row", list(PAPER_SETTINGS))
def test_paper_experiments_have_the_papers_settings(row):
    cfg = compose_cfg(f"+experiment=paper_{row}")
    task, arm, hz, n, h_enc, h_dec, epochs = PAPER_SETTINGS[row]
    assert (cfg.task.name, cfg.data.arm, cfg.data.hz) == (task, arm, hz)
    assert (cfg.model.N, cfg.model.h_enc, cfg.model.h_dec, cfg.trainer.max_epochs) == (n, h_enc, h_dec, epochs)
    assert cfg.cv.name == "louo" and cfg.cv.val_frac == 0 and cfg.model.name == "transformer"
    if task == "gesture_recog":  # the paper's decoding, whatever the default for new users is
        assert cfg.task.options.start == "random" and cfg.task.options.decoder == "autoregressive"
        assert cfg.task.options.beam == 1 and cfg.task.options.scheduled_sampling == 0
    assert cfg.data.features == "group"  # the 38 columns of the arm group
    if task == "gesture_pred":  # the paper's classifier, not the whole-trial defaults
        assert cfg.task.options.head == "classifier" and cfg.task.options.hold_prior is False
    if task == "traj_pred":  # the paper's absolute positions
        assert not (cfg.task.options.relative or cfg.task.options.damped or cfg.task.options.residual)


def _fake_job(sweep: Path, row: str, fold: str, metrics: dict):
    job = sweep / f"paper_{row}" / f"cv.fold={fold}"
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text(f"- +experiment=paper_{row}\n- cv.fold={fold}\n")
    task, arm = PAPER_SETTINGS[row][:2]
    (job / "metrics.json").write_text(json.dumps({"task": task, "arm": arm, "data_task": "Knot_Tying",
                                                  "data_root": "/data", "fold": fold, "metrics": metrics}))


def test_paper_figures_stand_only_beside_real_louo_results():
    rec = {"task": "gesture_pred", "arm": "mtm", "data_task": "Knot_Tying", "data_root": "/data", "fold": "1",
           "metrics": {"test/acc": 0.5}}
    paper = {(cv, root): aggregate([Job("j", "done", {}, {**rec, "cv": cv, "data_root": root})])[0]["paper"]
             for cv in ("louo", "loso", "holdout") for root in ("/data", "synthetic")}
    assert paper.pop(("louo", "/data")) == {"test/acc": 0.846}
    assert all(p == {} for p in paper.values())


def test_paper_tables_put_fold_means_beside_the_papers_numbers(tmp_path):
    from surgformer.metrics import AXES
    from surgformer.report import paper_tables

    for fold, acc in (("B", 0.5), ("C", 0.7)):
        _fake_job(tmp_path, "recog_mtm", fold, {"test/acc": acc, "test/acc_teacher_forced": 0.9,
                                                 "baseline/majority/acc": 0.25})
    traj = {f"test/{m}_{a}": 1.0 + i for m in ("rmse", "mae") for i, a in enumerate(AXES)}
    traj.update({"test/mae_d": 2.0, "baseline/constant_position/mae_d": 3.0, "baseline/constant_velocity/mae_d": 4.0})
    _fake_job(tmp_path, "traj_psm", "B", traj)
    text = paper_tables(tmp_path).read_text()
    assert "| **surgformer** | MTMs | 60.0% ± 14.1 (2 folds, Knot_Tying) |" in text
    assert "| **surgformer** | PSMs | not run |" in text  # recognition PSM: no sweep
    assert "| Transformer (paper) | MTMs | 89.3% |" in text and "| Transformer (paper) | MTMs | 84.6% |" in text
    assert "| **surgformer** | MAE | 1.00 | 2.00 | 3.00 | 4.00 | 5.00 | 6.00 | 7.00 | 8.00 |" in text
    assert "constant position 3.00 mm" in text and "majority 25.0%" in text


def test_compare_puts_separate_sweeps_side_by_side(tmp_path):
    from surgformer.report import compare

    for row, accs in (("recog_mtm", (0.4, 0.6)), ("recog_psm", (0.7, 0.9))):
        for fold, acc in zip("BC", accs):
            _fake_job(tmp_path, row, fold, {"test/acc": acc})
    text = compare([tmp_path / "paper_recog_mtm", tmp_path / "paper_recog_psm"])
    assert "| paper_recog_mtm | 2 | 0.5000 ± 0.1414 |" in text and "| paper_recog_psm | 2 | 0.8000 ± 0.1414 |" in text
    only_c = compare([tmp_path / "paper_recog_mtm", tmp_path / "paper_recog_psm"], folds="C")
    assert "| paper_recog_mtm | 1 | 0.6000 ± 0.0000 |" in only_c and "| paper_recog_psm | 1 | 0.9000" in only_c


def test_report_breaks_trajectory_error_down_by_gesture_with_a_plot(tmp_path):
    for fold, (g1, g2) in (("B", (2.0, 5.0)), ("C", (4.0, 7.0))):
        _fake_job(tmp_path, "traj_psm", fold, {"test/mae_d": 3.0, "test/by_gesture/G1/mae_d": g1,
                                                "test/by_gesture/G11/mae_d": g2, "test/by_gesture/G1/rmse_d": 9.0,
                                                "test/by_gesture/G1/windows": 10, "test/by_gesture/G11/windows": 20,
                                                "baseline/by_gesture/G1/constant_position/mae_d": 1.5})
    md, _ = write_report(tmp_path / "paper_traj_psm")
    text = md.read_text()
    # fold means per gesture, numerically ordered (G1 before G11), the plot beside the table
    assert "| G1 | 10 | 3.000 | 9.000 | 1.500 |\n| G11 | 20 | 6.000 | nan | nan |" in text
    assert "![MAE d by gesture](by_gesture_0.png)" in text
    assert (tmp_path / "paper_traj_psm" / "by_gesture_0.png").stat().st_size > 1000


def test_metrics_against_one_override_as_a_table_and_a_plot(tmp_path):
    from surgformer.report.versus import write_versus

    sweep = tmp_path / "ctx"
    values = {}
    for causal in ("true", "false"):
        for w in ("1.0", "10.0", "null"):
            for fold, acc in (("B", 0.5), ("C", 0.7)):
                acc += (0.1 if w == "null" else 0.0) + (0.05 if causal == "false" else 0.0)
                job = sweep / f"cv.fold={fold},model.causal={causal},model.window_s={w}"
                (job / ".hydra").mkdir(parents=True)
                (job / ".hydra" / "overrides.yaml").write_text(
                    f"- cv.fold={fold}\n- model.causal={causal}\n- model.window_s={w}\n")
                edit = f"test/trial/{'online' if causal == 'true' else 'offline'}/edit"  # each mode its own scores
                (job / "metrics.json").write_text(json.dumps({
                    "task": "gesture_recog", "arm": "psm", "data_task": "Knot_Tying", "data_root": "/d", "fold": fold,
                    "headline": ["test/acc", edit], "metrics": {"test/acc": acc, edit: acc / 2}}))
                values.setdefault((causal, w), []).append(acc)
    text = write_versus(sweep, "model.window_s").read_text()
    header = "| configuration | model.window_s=1.0 | model.window_s=10.0 | model.window_s=null |"
    assert header in text  # ordered by length, the whole trial last
    for causal in ("true", "false"):
        row = next(ln for ln in text.splitlines() if ln.startswith(f"| model.causal={causal}: test/acc |"))
        for w in ("1.0", "10.0", "null"):
            assert f"{sum(values[(causal, w)]) / 2:.4f} ±" in row
    assert "| model.causal=true: test/trial/online/edit |" in text  # online scores for online rows only
    assert "| model.causal=false: test/trial/offline/edit |" in text
    assert "model.causal=false: test/trial/online/edit" not in text
    assert (sweep / "versus_model_window_s.png").stat().st_size > 1000


def _a_console_a_person_can_follow(r, sweep):
    """Issue 21: every line a job logs names it, a progress line per finished job, no lines about accelerators
    nobody uses, and the sweep ends with its headline table and the report's path."""
    console = (r.stdout + r.stderr).splitlines()
    epochs = [ln for ln in console if "epoch 1/1" in ln]
    assert len(epochs) == 6 and {ln.split("[fold=")[1][0] for ln in epochs} == {"B", "C", "D"}
    assert all("d_ff=" in ln for ln in epochs)  # the other swept key names the job too
    progress = [ln for ln in console if "finished (" in ln]
    assert len(progress) == 6 and any("6 of 6 done" in ln for ln in progress)
    assert any("about" in ln and "min left" in ln for ln in progress)
    assert all("] - [fold=" in ln for ln in console if "[surgformer]" in ln)
    assert not [ln for ln in console if "run folder:" in ln]  # the jobs' own headline blocks: the progress line
    assert not [ln for ln in console if "GPU available" in ln or "TPU available" in ln]
    tail = [ln for ln in r.stdout.splitlines() if ln.strip()]
    assert tail[-1] == f"surgformer: sweep report written to {sweep / 'report.md'}"
    assert tail[-2].startswith("| ") and any(ln.startswith("## Side by side: gesture_pred") for ln in tail[-8:])


def test_a_damaged_expectation_is_rebuilt_from_multirun_yaml_or_named_never_empty(tmp_path):
    """A damaged expected_jobs.json must not make the report say that no job is missing."""
    import pytest

    sweep = tmp_path / "s"
    done = sweep / "cv.fold=B"
    (done / ".hydra").mkdir(parents=True)
    (done / ".hydra" / "overrides.yaml").write_text("- cv.fold=B\n")
    (done / "metrics.json").write_text(json.dumps({"task": "gesture_pred", "fold": "B", "metrics": {"test/acc": .5}}))
    (sweep / "expected_jobs.json").write_text('[{"cv.fold": "B"}, {"cv.fo')  # cut short
    with pytest.raises(ValueError, match="expected_jobs.json is damaged .*multirun.yaml cannot rebuild it"):
        collect(sweep)
    (sweep / "multirun.yaml").write_text("hydra:\n  overrides:\n    task: ['cv.fold=B,C,D']\n  sweeper: {}\n")
    jobs = collect(sweep)
    assert sorted((j.status, j.overrides["cv.fold"]) for j in jobs) == [("done", "B"), ("missing", "C"),
                                                                       ("missing", "D")]
    assert json.loads((sweep / "expected_jobs.json").read_text()) == [{"cv.fold": f} for f in "BCD"]
    (sweep / "expected_jobs.json").write_text('{"not": "a list"}')
    assert len(collect(sweep)) == 3


def test_a_damaged_job_record_of_its_overrides_is_named_not_read_as_the_defaults(tmp_path):
    """Read as "no overrides", a damaged .hydra/overrides.yaml would label its fold with the default configuration."""
    import pytest

    sweep = tmp_path / "s"
    for fold in "BC":
        done = sweep / f"cv.fold={fold}"
        (done / ".hydra").mkdir(parents=True)
        (done / ".hydra" / "overrides.yaml").write_text(f"- cv.fold={fold}\n- model.N=2\n")
        (done / "metrics.json").write_text(json.dumps({"task": "gesture_pred", "fold": fold,
                                                       "metrics": {"test/acc": .5}}))
    assert {j.config for j in collect(sweep)} == {"model.N=2"}
    for damage in (b"- cv.fold=C\n- [model.N=2\n", b"not: a list\n", b"\x00\xff\xfe"):
        (sweep / "cv.fold=C" / ".hydra" / "overrides.yaml").write_bytes(damage)
        with pytest.raises(ValueError, match=r"cv.fold=C/.hydra/overrides.yaml: damaged"):
            collect(sweep)


def test_the_report_names_gestures_as_the_dataset_does(tmp_path):
    """Runs on a dataset with its own label names (data.table.gestures) record them; the report shows them."""
    names = ["idle", "reach", *[f"x{k}" for k in range(2, 16)]]
    for fold in "BC":
        _fake_job(tmp_path, "traj_psm", fold, {"test/by_gesture/G1/mae_d": 2.0, "test/by_gesture/G1/windows": 10})
        path = tmp_path / "paper_traj_psm" / f"cv.fold={fold}" / "metrics.json"
        path.write_text(json.dumps({**json.loads(path.read_text()), "gesture_names": names}))
    text = write_report(tmp_path / "paper_traj_psm")[0].read_text()
    assert "| reach | 10 | 2.000 |" in text and "| G1 |" not in text
