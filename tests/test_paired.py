"""Issue 22.3: comparisons that are not noise: paired differences over folds (seeds averaged per fold), a 95%
interval, "better on k of n folds", ties that keep the simpler model."""

import math

import pytest

from surgformer.report import Job, aggregate
from surgformer.report.aggregate import best
from surgformer.report.paired import lower_is_better, paired
from surgformer.report.render import best_lines
from surgformer.report.versus import versus


def test_a_configuration_against_itself_is_a_tie_of_zero_width():
    a = {"B": 0.71, "C": 0.64, "D": 0.80}
    p = paired(a, dict(a))
    assert p["mean"] == 0 and p["lo"] == 0 and p["hi"] == 0 and p["better"] == 0 and p["verdict"] == "tie"


def test_paired_difference_and_t_interval_by_hand():
    a, b = {"B": 0.5, "C": 0.6, "D": 0.7, "E": 0.4}, {"B": 0.6, "C": 0.8, "D": 0.75, "X": 0.9}
    p = paired(a, b)  # folds B, C, D only (the ones both have): d = 0.1, 0.2, 0.05
    sd = math.sqrt(((0.1 - 0.35 / 3) ** 2 + (0.2 - 0.35 / 3) ** 2 + (0.05 - 0.35 / 3) ** 2) / 2)
    assert p["n"] == 3 and p["mean"] == pytest.approx(0.35 / 3)
    assert p["hi"] - p["mean"] == pytest.approx(4.303 * sd / math.sqrt(3))  # t(0.975, 2 dof)
    assert p["better"] == 3 and p["verdict"] == "tie"  # better on every fold, yet the interval spans zero
    clear = paired({f: 0.5 + 0.01 * i for i, f in enumerate("BCDEFGHI")}, {f: 0.6 + 0.01 * i for i, f in
                                                                           enumerate("BCDEFGHI")})
    assert clear["verdict"] == "better" and clear["lo"] == pytest.approx(0.1) and clear["better"] == 8
    # an error metric: lower is better, so a positive difference is worse
    assert lower_is_better("test/fde") and lower_is_better("val/loss") and not lower_is_better("test/acc")
    worse = paired({"B": 1.0, "C": 2.0, "D": 3.0}, {"B": 2.0, "C": 3.1, "D": 4.0}, lower_better=True)
    assert worse["verdict"] == "worse" and worse["better"] == 0
    assert paired({"B": 0.5}, {"B": 0.7})["verdict"] == "one fold: no interval"


def _job(config: dict, fold: str, seed: int, acc: float, val: float, n_params: int = 1000) -> Job:
    rec = {"task": "gesture_recog", "arm": "psm", "data_task": "Knot_Tying", "data_root": "/x", "fold": fold,
           "seed": seed, "metrics": {"test/acc": acc}, "headline": ["test/acc"], "monitor": "val/acc",
           "direction": "maximize", "validation": {"val/acc": val}, "n_params": n_params}
    return Job(f"{config},cv.fold={fold},seed={seed}", "done", {**config, "cv.fold": fold, "seed": str(seed)}, rec)


def test_seeds_are_averaged_per_fold_before_folds_are():
    jobs = [_job({"model.width": "64"}, f, s, acc, 0.5) for f, s, acc in
            [("B", 1, 0.6), ("B", 2, 0.8), ("B", 3, 0.7), ("C", 1, 0.4), ("C", 2, 0.5), ("C", 3, 0.6)]]
    (row,) = aggregate(jobs)
    assert row["n_folds"] == 2 and row["n_seeds"] == 3 and row["folds_of"]["test/acc"] == pytest.approx(
        {"B": 0.7, "C": 0.5})
    assert row["mean"]["test/acc"] == pytest.approx(0.6) and row["std"]["test/acc"] == pytest.approx(
        math.sqrt(0.02))  # over the 2 fold means, not the 6 jobs


def test_a_tie_on_validation_keeps_the_simpler_model():
    folds = "BCDEFGHI"
    noise = [0.01, -0.012, 0.004, -0.003, 0.008, -0.009, 0.002, -0.001]
    big = [_job({"model.width": "128"}, f, 0, 0.8, 0.70 + 0.02 * i, 90_000) for i, f in enumerate(folds)]
    small = [_job({"model.width": "32"}, f, 0, 0.79, 0.70 + 0.02 * i + n - 0.001, 9_000)
             for i, (f, n) in enumerate(zip(folds, noise))]
    rows = aggregate(big + small)
    row, metric, on_test = best(rows)
    assert metric == "val/acc" and not on_test
    assert row["config"] == "model.width=32" and row["kept_over"]["config"] == "model.width=128"
    text = "\n".join(best_lines(rows))
    assert "`model.width=128`" in text and "a tie keeps the simpler model: `model.width=32` (9000 parameters" in text
    # a clear gain on validation is no tie: the bigger model stays
    clear = [_job({"model.width": "32"}, f, 0, 0.7, 0.65 + 0.02 * i + n, 9_000)
             for i, (f, n) in enumerate(zip(folds, noise))]
    row, _, _ = best(aggregate(big + clear))
    assert row["config"] == "model.width=128" and not row["ties"]


def test_versus_tabulates_every_pair_of_values_fold_by_fold():
    jobs = []
    for w, shift in (("32", 0.0), ("64", 0.05), ("128", 0.051)):
        jobs += [_job({"model.width": w}, f, 0, 0.6 + shift + 0.01 * i, 0.5 + shift) for i, f in enumerate("BCD")]
    lines, _ = versus(aggregate(jobs), "model.width")
    text = "\n".join(lines)
    assert "| model.width=64 vs model.width=32 | test/acc | +0.0500 [+0.0500, +0.0500], better on 3 of 3 folds: " \
           "better |" in text
    assert "| model.width=128 vs model.width=32 | test/acc |" in text
    assert "| model.width=128 vs model.width=64 | val: val/acc | +0.0010 [+0.0010, +0.0010]" in text


def test_versus_pairs_two_overrides_taken_as_one_setting():
    """--vs A+B: a temperature with the margin chosen for it against the default pair, fold by fold; values in
    number order whatever order the jobs came in, labels as written."""
    jobs = []
    for (t, m), shift in ((("1.5", "0.8"), 0.03), (("1", "0.95"), 0.0), (("1.5", "0.95"), -0.02)):
        for i, f in enumerate("BCD"):
            jobs.append(_job({"test.change_temperature": t, "test.switch_margin": m}, f, 0, 0.6 + shift + 0.01 * i,
                             0.5 + shift))
    jobs.append(_job({"test.change_temperature": "2"}, "B", 0, 0.1, 0.1))  # lacks one part: left out
    lines, _ = versus(aggregate(jobs), "test.change_temperature+test.switch_margin")
    text = "\n".join(lines)
    key = "test.change_temperature+test.switch_margin"
    assert f"| configuration | {key}=1+0.95 | {key}=1.5+0.8 | {key}=1.5+0.95 |" in text
    assert f"| {key}=1.5+0.8 vs {key}=1+0.95 | test/acc | +0.0300 [+0.0300, +0.0300], better on 3 of 3 folds: " \
           "better |" in text
    assert f"{key}=2" not in text
    assert "| val: " not in text  # test-time options only: one training, so no training-monitor rows


def test_versus_compares_a_sweep_rescored_on_its_validation_trials():
    """surgformer.evaluate --split val writes val/ headlines (no test/ ones): --vs pairs them the same way."""
    jobs = []
    for w, shift in (("0", 0.0), ("3", 0.02)):
        for i, f in enumerate("BCD"):
            job = _job({"test.grammar_weight": w}, f, 0, 0.0, 0.5)
            job.record["metrics"] = {"val/next/acc": 0.9 + shift + 0.01 * i, "val/acc": 0.8 + shift}
            job.record["headline"] = ["val/next/acc", "val/acc"]
            jobs.append(job)
    text = "\n".join(versus(aggregate(jobs), "test.grammar_weight")[0])
    assert "| all: val/next/acc | 0.9100 ± 0.0100 (3) | 0.9300 ± 0.0100 (3) |" in text
    assert "| test.grammar_weight=3 vs test.grammar_weight=0 | val/next/acc | +0.0200 [+0.0200, +0.0200], " \
           "better on 3 of 3 folds: better |" in text
    # the re-scored val/acc (with the options), not training's monitor (without them: the same in both)
    assert "| val/acc | +0.0200 [" in text and "| val: val/acc |" not in text


def test_the_report_sets_each_model_metric_against_its_baselines_fold_by_fold():
    from surgformer.report.render import against_baselines

    jobs = []
    for i, f in enumerate("BCDE"):
        rec = {"task": "traj_pred", "fold": f, "headline": ["test/fde"], "monitor": "val/fde",
               "metrics": {"test/fde": 5.0 + i, "baseline/damped_velocity/fde": 6.0 + i,
                           "baseline/constant_position/fde": 5.0 + i + 0.1 * (-1) ** i, "baseline/x/ade": 1.0}}
        jobs.append(Job(f"cv.fold={f}", "done", {"cv.fold": f}, rec))
    text = "\n".join(against_baselines(aggregate(jobs)[0]))
    assert "| test/fde | damped_velocity | -1.0000 [-1.0000, -1.0000], better on 4 of 4 folds: better |" in text
    assert "| test/fde | constant_position | +0.0000 [" in text and "better on 2 of 4 folds: tie |" in text
    assert "ade" not in text  # only baselines scored the same way


def test_coverage_is_better_when_closer_to_its_level_not_higher():
    from surgformer.report.render import against_baselines

    jobs = [Job(f"cv.fold={f}", "done", {"cv.fold": f}, {
        "task": "traj_pred", "fold": f, "headline": ["test/coverage@90"],
        "metrics": {"test/coverage@90": 0.90 + d, "baseline/g/coverage@90": 0.99}})
        for f, d in zip("BCD", (0, .01, -.01))]
    text = "\n".join(against_baselines(aggregate(jobs)[0]))
    assert "| test/coverage@90: distance to 0.9 | g |" in text and "better on 3 of 3 folds" in text
    # and between two settings (--vs): 60% of endpoints in a 50% region is worse than 52%, though higher
    jobs = []
    for point, cov in (("mean", 0.52), ("mode", 0.60)):
        for i, f in enumerate("BCD"):
            job = _job({"task.options.point": point}, f, 0, 0.0, 0.5)
            job.record["metrics"] = {"test/coverage@50": cov + 0.01 * i}
            job.record["headline"] = ["test/coverage@50"]
            jobs.append(job)
    text = "\n".join(versus(aggregate(jobs), "task.options.point")[0])
    assert "| test/coverage@50: distance to 0.5 | +0.0800 [+0.0800, +0.0800], better on 0 of 3 folds: worse |" in text


def test_versus_over_two_sweeps_takes_an_unset_key_from_each_jobs_config(tmp_path):
    """Today's default in one sweep, data.pool=[Needle_Passing] in another: `report A B --vs data.pool` pairs
    them fold by fold, the default's value read from its config.yaml."""
    import json

    from surgformer.report.__main__ import main

    accs = {"alone": {"B": 0.70, "D": 0.75, "G": 0.72}, "pooled": {"B": 0.74, "D": 0.80, "G": 0.75}}
    for sweep, pool in (("alone", []), ("pooled", ["Needle_Passing"])):
        for fold, acc in accs[sweep].items():
            d = tmp_path / sweep / f"cv.fold={fold}"
            (d / ".hydra").mkdir(parents=True)
            over = [f"cv.fold={fold}"] + ([f"data.pool=[{','.join(pool)}]"] if pool else [])
            (d / ".hydra" / "overrides.yaml").write_text("\n".join(f"- {o}" for o in over) + "\n")
            (d / "config.yaml").write_text(f"data:\n  pool: {json.dumps(pool)}\n")
            rec = {"task": "gesture_recog", "fold": fold, "seed": 0, "metrics": {"test/acc": acc},
                   "headline": ["test/acc"], "monitor": "val/acc", "direction": "maximize",
                   "validation": {"val/acc": acc}, "data_task": "Knot_Tying", "data_root": "/x", "arm": "psm"}
            if pool:
                rec["pool"] = {"tasks": {"Knot_Tying": 28, "Needle_Passing": 24}, "mode": "joint", "task_input": True}
            (d / "metrics.json").write_text(json.dumps(rec))
    assert main([str(tmp_path / "alone"), str(tmp_path / "pooled"), "--vs", "data.pool"]) == 0
    md = (tmp_path / "alone" / "versus_data_pool.md").read_text()
    assert "data.pool=[]" in md and "data.pool=[Needle_Passing]" in md
    assert "+0.0400 [" in md and "better on 3 of 3 folds" in md  # the pooled sweep against the default, paired
    # a run made before a key existed (its config.yaml lacks it) takes the key's documented default
    for d in (tmp_path / "alone").iterdir():
        if d.is_dir():
            (d / "config.yaml").write_text("data:\n  source: synthetic\ntask:\n  name: gesture_recog\nmodel:\n"
                                           "  name: mstcn\ncv:\n  name: louo\n")
    assert main([str(tmp_path / "alone"), str(tmp_path / "pooled"), "--vs", "data.pool"]) == 0
    assert "data.pool=[]" in (tmp_path / "alone" / "versus_data_pool.md").read_text()
    # the same job names in both folders: each job's config is read in its own folder, whatever the order
    assert main([str(tmp_path / "pooled"), str(tmp_path / "alone"), "--vs", "data.pool"]) == 0
    assert "data.pool=[]" in (tmp_path / "pooled" / "versus_data_pool.md").read_text()
    assert main([str(tmp_path / "pooled")]) == 0  # its own report says what it learnt from
    assert ("trained on Knot_Tying 28 trials, Needle_Passing 24 trials (first fold; joint, task input)"
            in (tmp_path / "pooled" / "report.md").read_text())


def test_versus_over_folders_lines_up_settings_written_differently(tmp_path):
    """A 1 s sweep that set next_weight=1 (then not the default) beside a 2 s sweep that left it at its config's
    1.0 and tied t_obs to the horizon: one line over the horizons, not one per folder."""
    import json

    from surgformer.report.versus import write_versus

    for sweep, t, over in (("h1", 1.0, ["task.options.next_weight=1"]),
                           ("h2", 2.0, ["data.t_pred=2", "data.t_obs=${data.t_pred}"])):
        for fold, acc in (("B", 0.9 / t), ("D", 0.8 / t)):
            d = tmp_path / sweep / f"cv.fold={fold}"
            (d / ".hydra").mkdir(parents=True)
            (d / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in [f"cv.fold={fold}", *over]))
            (d / "config.yaml").write_text(f"data:\n  t_pred: {t}\n  t_obs: {t}\ntask:\n  options:\n"
                                           "    next_weight: 1.0\n")
            (d / "metrics.json").write_text(json.dumps({
                "task": "gesture_pred", "fold": fold, "seed": 0, "metrics": {"test/acc": acc},
                "headline": ["test/acc"], "monitor": "val/acc", "direction": "maximize"}))
    text = write_versus([tmp_path / "h2", tmp_path / "h1"], "data.t_pred").read_text()
    assert "| configuration | data.t_pred=1 | data.t_pred=2 |" in text
    assert "| all: test/acc | 0.8500 ± 0.0707 (2) | 0.4250 ± 0.0354 (2) |" in text
    from surgformer.report.__main__ import main  # --metrics: only those (a metric no job has: none left)

    assert main([str(tmp_path / "h2"), str(tmp_path / "h1"), "--vs", "data.t_pred", "--metrics", "test/x"]) == 2


def test_versus_over_folders_fills_a_top_level_key(tmp_path):
    """`--vs ensemble` over the default's sweep and an ensemble's: the default's jobs take ensemble=1 (a key
    without a dot, once left out as if a group choice) from their config; a group choice is not filled."""
    import json

    from surgformer.report.versus import write_versus

    for sweep, over, accs in (("single", [], (0.70, 0.75)), ("ens", ["ensemble=3"], (0.72, 0.78))):
        for fold, acc in zip("BD", accs):
            d = tmp_path / sweep / f"cv.fold={fold}"
            (d / ".hydra").mkdir(parents=True)
            (d / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in [f"cv.fold={fold}", *over]))
            (d / "config.yaml").write_text(f"ensemble: {3 if over else 1}\nmodel:\n  name: mstcn\n")
            (d / "metrics.json").write_text(json.dumps({
                "task": "gesture_recog", "fold": fold, "seed": 0, "metrics": {"test/acc": acc},
                "headline": ["test/acc"], "monitor": "val/acc", "direction": "maximize"}))
    text = write_versus([tmp_path / "single", tmp_path / "ens"], "ensemble").read_text()
    assert "| configuration | ensemble=1 | ensemble=3 |" in text
    assert "| ensemble=3 vs ensemble=1 | test/acc | +0.0250 [" in text and "better on 2 of 2 folds" in text
    from surgformer.report.versus import _configured

    assert _configured(tmp_path / "single" / "cv.fold=B", "model") is None  # model=...: a group, no value


def test_each_forecast_metric_is_judged_against_its_best_baseline():
    """The better baseline by the mean over folds is the one compared (hold over the grammar here), fold by fold;
    a record written before `rivals` existed takes them from its task."""
    from surgformer.report.paired import versus_best
    from surgformer.report.render import against_best

    folds = {"B": (0.90, 0.88, 0.70), "C": (0.86, 0.85, 0.72), "D": (0.91, 0.88, 0.66), "E": (0.89, 0.87, 0.70)}
    jobs = [Job(f"cv.fold={f}", "done", {"cv.fold": f}, {"fold": f, "task": "gesture_pred", "metrics": {
        "test/acc": m, "baseline/previous_gesture/acc": h, "baseline/grammar/acc": g}}) for f, (m, h, g) in
        folds.items()]
    (row,) = aggregate(jobs)
    assert row["rivals"]["test/acc"] == ["previous_gesture", "grammar"]  # from the task: the record had none
    (v,) = versus_best(row)
    assert v["baseline"] == "previous_gesture" and v["base"] == pytest.approx(0.87)
    assert v["paired"]["mean"] == pytest.approx(0.02) and v["paired"]["better"] == 4 and v["paired"]["verdict"] == \
        "better"
    assert "| test/acc | 0.8900 | previous_gesture | 0.8700 |" in "\n".join(against_best(row))
