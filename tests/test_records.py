"""Results kept as records (surgformer/report/records.py): a record renders into its docs' tables, a changed
figure changes the table, a doc naming no record is an error, and a sweep becomes a row with its folds."""

import json
import math
import shutil

import pytest

from surgformer.report import records
from tests.conftest import REPO


def _copy(tmp_path):
    shutil.copytree(REPO / "results", tmp_path / "results")
    (tmp_path / "docs").mkdir()
    shutil.copy(REPO / "docs" / "results.md", tmp_path / "docs" / "results.md")
    shutil.copy(REPO / "README.md", tmp_path / "README.md")
    return tmp_path


def test_a_changed_figure_changes_the_docs_table(tmp_path):
    root = _copy(tmp_path)
    path = root / "results" / "kt_recognition.json"
    rec = json.loads(path.read_text())
    rec["rows"][0]["values"]["test/acc"] = [0.123, 0.01]
    path.write_text(json.dumps(rec))
    assert records.update(root / "results", root, check=True) == [root / "README.md", root / "docs" / "results.md"]
    records.update(root / "results", root)
    assert "12.3 ± 1.0" in (root / "docs" / "results.md").read_text()
    assert records.update(root / "results", root, check=True) == []


def test_a_marker_naming_no_record_and_a_record_missing_a_field_are_errors(tmp_path):
    root = _copy(tmp_path)
    (root / "docs" / "results.md").write_text("<!-- record: nothing_here -->\n<!-- /record -->\n")
    with pytest.raises(ValueError, match="names no record results/nothing_here.json"):
        records.update(root / "results", root)
    (root / "results" / "bad.json").write_text(json.dumps({"title": "x"}))
    with pytest.raises(ValueError, match="bad.json: a record needs data, command, machine, date, commit"):
        records.load(root / "results")


def test_joined_records_make_one_excerpt(tmp_path):
    """A task's forecasts in one small table: the prediction's and the trajectory's rows under one head."""
    root = _copy(tmp_path)
    doc = root / "docs" / "results.md"
    doc.write_text("<!-- record: np_prediction_vs_best+np_trajectory_vs_best columns=baseline,paired -->\n"
                   "<!-- /record -->\n")
    records.update(root / "results", root)
    lines = doc.read_text().splitlines()
    assert lines[1].startswith("| Needle_Passing | best baseline |") and len(lines) == 1 + 2 + 5 + 2 + 1
    assert lines[3].startswith("| all steps |") and lines[-2].startswith("| ADE mm | damped_velocity |")
    doc.write_text("<!-- record: np_prediction_vs_best+np_trajectory_vs_best -->\n<!-- /record -->\n")
    with pytest.raises(ValueError, match="joined records make an excerpt"):
        records.update(root / "results", root)
    doc.write_text("<!-- record: np_prediction_vs_best+kt_recognition columns=baseline -->\n<!-- /record -->\n")
    with pytest.raises(ValueError, match="need the same columns"):
        records.update(root / "results", root)


def test_cells_render_means_spreads_and_paired_differences():
    assert records.cell([0.755, 0.106], "pct") == "75.5 ± 10.6"
    assert records.cell({"d": -0.021, "lo": -0.041, "hi": -0.002, "better": 1, "of": 8, "verdict": "worse"},
                        "pct") == "-2.1 [-4.1, -0.2], 1 of 8: worse"
    assert records.cell(7.304, "f2") == "7.30" and records.cell(None, "f2") == ""
    assert records.cell(math.nan, "f2") == "n/a"
    rec = json.loads((REPO / "results" / "kt_trajectory.json").read_text())
    table = records.render(rec, rows=["default", "dcv"], columns=["test/fde"])
    assert table.splitlines()[2].startswith("| **3 MS-TCNs") and len(table.splitlines()) == 4
    with pytest.raises(ValueError, match="no rows"):
        records.render(rec, rows=["nope"])


def test_a_sweep_becomes_a_row_with_its_folds(tmp_path):
    for fold, acc in (("B", 0.70), ("C", 0.80), ("D", 0.90)):
        job = tmp_path / "sweep" / f"cv.fold={fold}"
        (job / "checkpoints").mkdir(parents=True)
        (job / "metrics.json").write_text(json.dumps({"fold": fold, "data_task": "Knot_Tying", "cv": "louo",
                                                      "headline": ["test/acc"], "metrics": {"test/acc": acc}}))
    out = tmp_path / "results" / "mine.json"
    rec = records.record_sweep(tmp_path / "sweep", out, "default", "the default", "python train.py -m sweep=louo")
    row = rec["rows"][0]
    assert row["folds"] == ["B", "C", "D"] and row["per_fold"]["test/acc"] == {"B": 0.7, "C": 0.8, "D": 0.9}
    assert row["values"]["test/acc"] == [pytest.approx(0.8), pytest.approx(0.1)]
    assert rec["command"] == "python train.py -m sweep=louo" and rec["date"] and rec["machine"]
    records.record_sweep(tmp_path / "sweep", out, "default", "again")  # the same id: replaced, not added
    assert [r["label"] for r in json.loads(out.read_text())["rows"]] == ["again"]
    assert "mine" in records.load(out.parent)
    # a row with a role (the bold default), remade from two sweeps that split the folds: in place, role kept
    rec = json.loads(out.read_text())
    rec["rows"] = [{**rec["rows"][0], "role": "default"}, {"id": "hold", "label": "hold", "values": {}}]
    out.write_text(json.dumps(rec))
    job = tmp_path / "more" / "cv.fold=E"
    (job / "checkpoints").mkdir(parents=True)
    (job / "metrics.json").write_text(json.dumps({"fold": "E", "headline": [], "metrics": {"test/acc": 0.6}}))
    rows = records.record_sweep([tmp_path / "sweep", tmp_path / "more"], out, "default", "the default")["rows"]
    assert [r["id"] for r in rows] == ["default", "hold"] and rows[0]["role"] == "default"
    assert rows[0]["folds"] == ["B", "C", "D", "E"] and rows[0]["values"]["test/acc"][0] == pytest.approx(0.75)


def test_a_cascade_becomes_its_record_with_the_estimates_paired_against_the_baselines(tmp_path):
    """Three folds of a cascade's output: each row the mean over folds of its metric, the paired row the
    estimates minus the baselines fed the same, fold by fold (accuracies in points, errors lower-is-better)."""
    est = {"B": 0.60, "C": 0.70, "D": 0.65}
    hold = {"B": 0.58, "C": 0.66, "D": 0.64}
    fde = {"B": 6.0, "C": 7.0, "D": 8.0}
    for f in est:
        m = {"recog/end_to_end/acc": 0.7, "pred/gt_fed/acc": 0.9, "pred/estimate_fed/acc": est[f],
             "pred/baseline/hold_estimate/acc": hold[f], "traj/estimate_fed/fde": fde[f],
             "traj/baseline/damped_velocity/fde": fde[f] + 1.0}
        (tmp_path / f"cv.fold={f}").mkdir()
        (tmp_path / f"cv.fold={f}" / "metrics.json").write_text(json.dumps(
            {"fold": f, "data_task": "Needle_Passing", "arm": "psm", "metrics": m}))
    rec = records.record_cascade(tmp_path, tmp_path / "c.json", "cmd")
    rows = {r["id"]: r["values"] for r in rec["rows"]}
    assert rows["est"]["pred"] == pytest.approx(0.65) and rows["est_base"]["pred"] == pytest.approx(1.88 / 3, abs=1e-6)
    assert rows["gt"] == {"recog": 0.7, "pred": 0.9} and "next" not in rows["est"]  # absent metrics stay out
    # +2, +4, +1 points: mean +2.33, t(2) interval +-3.79 -> a tie; FDE 1 mm lower on every fold -> better
    assert rows["paired"]["pred"].startswith("+2.3 [") and rows["paired"]["pred"].endswith(": tie")
    assert rows["paired"]["fde"] == "-1.00 [-1.00, -1.00]: better"
    assert json.loads((tmp_path / "c.json").read_text())["title"] == "The three tasks end to end, Needle_Passing LOUO"
