"""Combine the jobs of a sweep into one report: `python -m surgformer.report MULTIRUN_DIR`.

Written at the end of every multirun (the Hydra callback below) and on demand. Per configuration (a job's
overrides less `cv.fold`): mean and standard deviation over folds of every metric, the number of folds, the
per-fold table, and the paper's figure beside ours where SPEC.md has one. Failed, skipped (invalid config) and
missing jobs are listed, never averaged in.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from hydra.experimental.callback import Callback

from surgformer.tasks import AXES

# The paper's numbers (JIGSAWS Suturing, LOUO; SPEC.md): (task, arm) -> {metric: value}
PAPER_TRAJ = {"rmse": [3.15, 3.03, 3.30, 2.93, 3.93, 4.21, 4.22, 4.92], "mae": [2.86, 2.85, 3.00, 2.71, 3.60, 3.88,
                                                                             3.84, 4.44]}
PAPER = {
    ("gesture_recog", "mtm"): {"test/acc": 0.893}, ("gesture_recog", "psm"): {"test/acc": 0.892},
    ("gesture_pred", "mtm"): {"test/acc": 0.846}, ("gesture_pred", "psm"): {"test/acc": 0.840},
    ("traj_pred", "psm"): {f"test/{m}_{a}": v for m, vals in PAPER_TRAJ.items() for a, v in zip(AXES, vals)},
}
STATUS_FILES = {"metrics.json": "done", "failed.json": "failed", "skipped.json": "skipped"}


@dataclass
class Job:
    name: str
    status: str  # done | failed | skipped | missing
    overrides: dict[str, str] = field(default_factory=dict)
    record: dict = field(default_factory=dict)

    @property
    def config(self) -> str:
        """The configuration a fold belongs to: every override but the fold (and Hydra's own)."""
        keep = [f"{k}={v}" for k, v in sorted(self.overrides.items()) if k != "cv.fold" and not k.startswith("hydra")]
        return ",".join(keep) or "(defaults)"


def _overrides(job_dir: Path) -> dict[str, str]:
    path = job_dir / ".hydra" / "overrides.yaml"
    items = yaml.safe_load(path.read_text()) if path.is_file() else []
    return dict(item.lstrip("+~").split("=", 1) for item in items or [] if "=" in item)


def expected_jobs(config) -> list[dict[str, str]]:
    """The jobs a multirun asks for (its command-line sweeps times hydra.sweeper.params), as override dicts."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from omegaconf import OmegaConf

    args = list(config.hydra.overrides.task)
    params = config.hydra.sweeper.get("params")
    params = OmegaConf.to_container(params, resolve=True) if params is not None else {}
    given = {a.split("=", 1)[0].lstrip("+~") for a in args}
    args += [f"{k}={v}" for k, v in params.items() if k not in given]
    parsed = OverridesParser.create().parse_overrides(args)
    jobs = []
    for batch in BasicSweeper.split_arguments(parsed, None):
        jobs += [dict(o.lstrip("+~").split("=", 1) for o in job) for job in batch]
    return jobs


def collect(sweep_dir: str | Path) -> list[Job]:
    sweep_dir = Path(sweep_dir)
    jobs = []
    for d in sorted(p for p in sweep_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
        status = next((s for f, s in STATUS_FILES.items() if (d / f).is_file()), None)
        if status is None and not (d / ".hydra").is_dir():
            continue
        record = json.loads((d / next(f for f, s in STATUS_FILES.items() if s == status)).read_text()) if status else {}
        jobs.append(Job(d.name, status or "missing", _overrides(d), record))
    present = [j.overrides for j in jobs]
    expected = sweep_dir / "expected_jobs.json"
    for exp in json.loads(expected.read_text()) if expected.is_file() else []:
        if not any(all(o.get(k) == v for k, v in exp.items()) for o in present):
            jobs.append(Job(",".join(f"{k}={v}" for k, v in sorted(exp.items())), "missing", exp))
    return jobs


def _mean_std(values: list[float]) -> tuple[float, float]:
    n = len(values)
    mean = sum(values) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
    return mean, std


def aggregate(jobs: list[Job]) -> list[dict]:
    """One row per configuration: folds present, and mean/std over folds of every metric."""
    groups: dict[str, list[Job]] = {}
    for j in jobs:
        if j.status == "done":
            groups.setdefault(j.config, []).append(j)
    rows = []
    for config, members in groups.items():
        metrics = sorted({m for j in members for m in j.record["metrics"]})
        row = {"config": config, "task": members[0].record["task"], "arm": members[0].record["arm"],
               "data_task": members[0].record["data_task"], "folds": sorted(str(j.record.get("fold")) for j in members),
               "n_folds": len(members), "mean": {}, "std": {}}
        for m in metrics:
            values = [j.record["metrics"][m] for j in members if m in j.record["metrics"]]
            row["mean"][m], row["std"][m] = _mean_std(values)
        # the paper's figures are LOUO means on real Suturing: not beside synthetic, LOSO or holdout results
        comparable = members[0].record.get("data_root") != "synthetic" and members[0].record.get("cv", "louo") == "louo"
        row["paper"] = PAPER.get((row["task"], row["arm"]), {}) if comparable else {}
        rows.append(row)
    return rows


CASCADE = ["recog/teacher_forced/acc", "recog/end_to_end/acc", "pred/gt_fed/acc", "pred/estimate_fed/acc",
           "traj/gt_fed/mae_d", "traj/estimate_fed/mae_d", "traj/gt_fed/rmse_d", "traj/estimate_fed/rmse_d",
           "pred/windows", "traj/windows"]


def _headline(task: str) -> list[str]:
    if task == "cascade":  # surgformer/cascade.py: every stage ground-truth-fed beside estimate-fed
        return CASCADE
    if task == "traj_pred":
        return ["test/mae_d1", "test/mae_d2", "test/rmse_d1", "test/rmse_d2", "test/mae_d",
                "baseline/constant_position/mae_d", "baseline/constant_velocity/mae_d"]
    out = ["test/acc"] + (["test/acc_teacher_forced", "baseline/previous_frame_teacher_forced/acc"]
                          if task == "gesture_recog" else ["baseline/previous_gesture/acc"])
    segmental = [f"test/trial/{mode}/{k}" for mode in ("online", "offline")
                 for k in ("frame_acc", "edit", "f1@10", "f1@25", "f1@50")]
    return out + ["baseline/majority/acc"] + segmental


def _side_by_side(rows: list[dict]) -> list[str]:
    """One line per configuration of a task, its headline metrics as mean ± std over folds."""
    lines = []
    for task in dict.fromkeys(r["task"] for r in rows):
        members = [r for r in rows if r["task"] == task]
        cols = [m for m in _headline(task) if any(m in r["mean"] for r in members)]
        lines += [f"## Side by side: {task}", "", "| configuration | folds | " + " | ".join(cols) + " |",
                  "|---|---|" + "---|" * len(cols)]
        for r in members:
            cells = [f"{r['mean'][m]:.4f} ± {r['std'][m]:.4f}" if m in r["mean"] else "" for m in cols]
            lines.append(f"| {r['config']} | {r['n_folds']} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def _gestures(row: dict) -> list[str]:
    return sorted({m.split("/")[2] for m in row["mean"] if m.startswith("test/by_gesture/")}, key=lambda g: int(g[1:]))


def _by_gesture_png(i: int) -> str:
    return f"by_gesture_{i}.png"


def _by_gesture(row: dict, i: int) -> list[str]:
    """Trajectory error by the gesture performed at the predicted step, mean over folds (plot: write_report)."""
    gestures, m = _gestures(row), row["mean"]
    if not gestures:
        return []
    lines = ["By gesture performed at the last predicted step (mean over folds; mm):", "",
             "| gesture | windows | MAE d | RMSE d | constant position MAE d |", "|---|---|---|---|---|"]
    for g in gestures:
        lines.append(f"| {g} | {m.get(f'test/by_gesture/{g}/windows', 0):.0f} | "
                     f"{m.get(f'test/by_gesture/{g}/mae_d', float('nan')):.3f} | "
                     f"{m.get(f'test/by_gesture/{g}/rmse_d', float('nan')):.3f} | "
                     f"{m.get(f'baseline/by_gesture/{g}/constant_position/mae_d', float('nan')):.3f} |")
    return lines + ["", f"![MAE d by gesture]({_by_gesture_png(i)})", ""]


def _plot_by_gesture(sweep_dir: Path, rows: list[dict]) -> None:
    from surgformer import plots

    for i, row in enumerate(rows):
        gestures, m = _gestures(row), row["mean"]
        if gestures:
            fig = plots.per_gesture_errors(
                [int(g[1:]) for g in gestures], [m.get(f"test/by_gesture/{g}/mae_d", float("nan")) for g in gestures],
                [m.get(f"baseline/by_gesture/{g}/constant_position/mae_d", float("nan")) for g in gestures],
                [round(m.get(f"test/by_gesture/{g}/windows", 0)) for g in gestures], "MAE d",
                f"{row['data_task']} ({row['arm']}), mean over {row['n_folds']} fold(s); n: windows per fold")
            fig.savefig(sweep_dir / _by_gesture_png(i), dpi=120)
            plots.plt.close(fig)


def render(sweep_dir: Path, jobs: list[Job], rows: list[dict]) -> str:
    lines = [f"# Sweep report: {sweep_dir}", ""]
    counts = {s: sum(j.status == s for j in jobs) for s in ("done", "failed", "skipped", "missing")}
    lines.append("jobs: " + ", ".join(f"{n} {s}" for s, n in counts.items()))
    lines.append("")
    if len(rows) > 1:
        lines += _side_by_side(rows)
    for i, row in enumerate(rows):
        lines += [f"## {row['config']}", "",
                  f"{row['task']} on {row['data_task']} ({row['arm']}), {row['n_folds']} fold(s): "
                  f"{', '.join(row['folds'])}", "",
                  "| metric | mean | std | paper (Suturing) |", "|---|---|---|---|"]
        for m in _headline(row["task"]):
            if m in row["mean"]:
                paper = row["paper"].get(m)
                lines.append(f"| {m} | {row['mean'][m]:.4f} | {row['std'][m]:.4f} | "
                             f"{'' if paper is None else paper} |")
        cols = [m for m in _headline(row["task"]) if m in row["mean"]]
        lines += ["", "| fold | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
        for j in sorted((j for j in jobs if j.status == "done" and j.config == row["config"]),
                        key=lambda j: str(j.record.get("fold"))):
            vals = [f"{j.record['metrics'].get(m, float('nan')):.4f}" for m in cols]
            lines.append(f"| {j.record.get('fold')} | " + " | ".join(vals) + " |")
        lines.append("")
        lines += _by_gesture(row, i)
    problems = [j for j in jobs if j.status != "done"]
    if problems:
        lines += ["## Not averaged in", ""]
        for j in problems:
            why = j.record.get("reason") or j.record.get("error") or "no metrics.json (killed, or never run)"
            lines.append(f"- {j.status}: `{j.name}`: {why}")
        lines.append("")
    if any("holdout" in str(j.record.get("split", "")) or j.overrides.get("cv") == "holdout" for j in jobs):
        lines += ["Note: the shuffled holdout split puts overlapping windows on both sides; its figures are "
                  "optimistic. LOUO is the figure that counts.", ""]
    best = _best(rows)
    if best:
        lines += [f"Best configuration by {best[1]}: `{best[0]['config']}` ({best[0]['mean'][best[1]]:.4f})", ""]
    return "\n".join(lines)


def _best(rows: list[dict]):
    if not rows:
        return None
    metric = "test/mae_d" if rows[0]["task"] == "traj_pred" else "test/acc"
    cands = [r for r in rows if metric in r["mean"]]
    if not cands:
        return None
    pick = min if metric == "test/mae_d" else max
    return pick(cands, key=lambda r: r["mean"][metric]), metric


def write_report(sweep_dir: str | Path) -> tuple[Path, Path]:
    sweep_dir = Path(sweep_dir)
    jobs = collect(sweep_dir)
    rows = aggregate(jobs)
    md = sweep_dir / "report.md"
    md.write_text(render(sweep_dir, jobs, rows))
    _plot_by_gesture(sweep_dir, rows)
    csv_path = sweep_dir / "report.csv"
    metrics = sorted({m for r in rows for m in r["mean"]})
    with open(csv_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["config", "task", "data_task", "arm", "n_folds", "folds"]
                   + [f"{m} {s}" for m in metrics for s in ("mean", "std")] + [f"paper {m}" for m in metrics])
        for r in rows:
            w.writerow([r["config"], r["task"], r["data_task"], r["arm"], r["n_folds"], " ".join(r["folds"])]
                       + [r[s].get(m, "") for m in metrics for s in ("mean", "std")]
                       + [r["paper"].get(m, "") for m in metrics])
        for j in jobs:
            if j.status != "done":
                w.writerow([j.name, j.status])
    return md, csv_path


class ReportCallback(Callback):
    """Hydra callback: note the jobs a multirun asks for when it starts (so missing ones can be listed), and
    write report.md / report.csv into the sweep folder when it ends."""

    def on_multirun_start(self, config, **kwargs) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        sweep_dir.mkdir(parents=True, exist_ok=True)
        (sweep_dir / "expected_jobs.json").write_text(json.dumps(expected_jobs(config), indent=1))

    def on_multirun_end(self, config, **kwargs) -> None:
        md, _ = write_report(Path(config.hydra.sweep.dir))
        print(f"surgformer: sweep report written to {md}")


PAPER_ROWS = ["recog_mtm", "recog_psm", "pred_mtm", "pred_psm", "traj_psm"]
PEERS = {"recog": [("Fusion-KVE", "PSMs+Video", "86.3%"), ("Forward LSTM", "PSMs", "80.5%"),
                   ("Bidir. LSTM", "PSMs", "83.3%")],
         "pred": [("daVinciNet", "PSMs+Video", "84.3%")]}
DAVINCINET = {"rmse": [2.81, 2.42, 3.28, 4.16, 3.80, 4.26, 4.75, 5.92],
              "mae": [2.19, 1.95, 2.86, 3.70, 3.42, 3.91, 4.31, 5.34]}


def _baseline_lines(rows: dict, names: tuple, metrics: tuple) -> list[str]:
    """The trivial baselines on the same test windows as each row (LOUO means)."""
    out = []
    for name in names:
        r = rows.get(name)
        if r:
            vals = ", ".join(f"{m.split('/')[1].replace('_', ' ')} {100 * r['mean'][m]:.1f}%" for m in metrics
                             if m in r["mean"])
            out.append(f"Trivial baselines on the same test windows ({name[-3:].upper()}): {vals}.")
    return out


def paper_tables(out_dir: str | Path) -> Path:
    """The paper's three tables (recognition, prediction, trajectory) from the five `paper_*` LOUO sweeps
    written by `make reproduce` into out_dir/paper_<row>/, ours beside the paper's."""
    out_dir = Path(out_dir)
    rows = {}
    for name in PAPER_ROWS:
        d = out_dir / f"paper_{name}"
        if d.is_dir():
            write_report(d)
            agg = aggregate(collect(d))
            rows[name] = agg[0] if agg else None
    def acc(name):
        r = rows.get(name)
        if not r:
            return "not run"
        return (f"{100 * r['mean']['test/acc']:.1f}% ± {100 * r['std']['test/acc']:.1f} "
                f"({r['n_folds']} folds, {r['data_task']})")
    lines = ["# The paper's tables, reproduced", "",
             "Ours: LOUO mean ± std over folds on the data named; the paper's: JIGSAWS Suturing, 39 trials.", "",
             "## Gesture recognition (30 Hz; end to end: autoregressive decoding from the start vector)", "",
             "| | data sources | accuracy |", "|---|---|---|"]
    lines += [f"| {n} | {src} | {a} |" for n, src, a in PEERS["recog"]]
    lines += ["| Transformer (paper) | MTMs | 89.3% |", "| Transformer (paper) | PSMs | 89.2% |",
              f"| **surgformer** | MTMs | {acc('recog_mtm')} |", f"| **surgformer** | PSMs | {acc('recog_psm')} |", ""]
    for name in ("recog_mtm", "recog_psm"):
        r = rows.get(name)
        if r and "test/acc_teacher_forced" in r["mean"]:
            lines.append(f"Teacher-forced accuracy ({name[-3:].upper()}; the decoder fed true previous labels, "
                         f"not an end-to-end figure): {100 * r['mean']['test/acc_teacher_forced']:.1f}%.")
    lines += _baseline_lines(rows, ("recog_mtm", "recog_psm"), ("baseline/majority/acc",))
    lines += ["", "## Gesture prediction, 1 s ahead (10 Hz; the decoder fed ground-truth current gestures, "
              "as in the paper)", "", "| | data sources | accuracy |", "|---|---|---|"]
    lines += [f"| {n} | {src} | {a} |" for n, src, a in PEERS["pred"]]
    lines += ["| Transformer (paper) | MTMs | 84.6% |", "| Transformer (paper) | PSMs | 84.0% |",
              f"| **surgformer** | MTMs | {acc('pred_mtm')} |", f"| **surgformer** | PSMs | {acc('pred_psm')} |", ""]
    lines += _baseline_lines(rows, ("pred_mtm", "pred_psm"), ("baseline/majority/acc", "baseline/previous_gesture/acc"))
    lines += ["", "## Trajectory prediction, PSM, 1 s ahead, last step, mm (the decoder fed ground-truth future "
              "gestures, as in the paper)", "", "| | metric | " + " | ".join(AXES) + " |",
              "|---|---|" + "---|" * len(AXES)]
    r = rows.get("traj_psm")
    for metric in ("rmse", "mae"):
        lines.append(f"| daVinciNet | {metric.upper()} | " + " | ".join(f"{v:.2f}" for v in DAVINCINET[metric]) + " |")
        lines.append(f"| Transformer (paper) | {metric.upper()} | "
                     + " | ".join(f"{v:.2f}" for v in PAPER_TRAJ[metric]) + " |")
        ours = " | ".join(f"{r['mean'][f'test/{metric}_{a}']:.2f}" for a in AXES) if r else " | ".join(["not run"] * 8)
        lines.append(f"| **surgformer** | {metric.upper()} | {ours} |")
    if r:
        lines += ["", "Trivial baselines on the same test windows (MAE d, mean of both arms): constant position "
                  f"{r['mean']['baseline/constant_position/mae_d']:.2f} mm, constant velocity "
                  f"{r['mean']['baseline/constant_velocity/mae_d']:.2f} mm; "
                  f"surgformer {r['mean']['test/mae_d']:.2f} mm."]
    path = out_dir / "paper_tables.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def compare(sweep_dirs: list[str | Path], folds: str | None = None) -> str:
    """Side-by-side tables of several sweeps (e.g. decoders and baselines run separately): one line per
    configuration, named by its sweep folder (and its overrides when the folder holds several); `folds`
    (e.g. "B" or "BCD") keeps only those folds, so sweeps of different extent compare on the same users."""
    rows = []
    for d in sweep_dirs:
        jobs = [j for j in collect(d) if folds is None or str(j.record.get("fold")) in folds]
        agg = aggregate(jobs)
        rows += [dict(r, config=Path(d).name if len(agg) == 1 else f"{Path(d).name}: {r['config']}") for r in agg]
    return "\n".join(_side_by_side(rows))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m surgformer.report", description=__doc__)
    p.add_argument("sweep_dir", nargs="+", help="a multirun folder; with --paper, the folder holding the paper_* "
                                                "sweeps; with --compare, several")
    p.add_argument("--paper", action="store_true", help="write the paper's three tables (see make reproduce)")
    p.add_argument("--compare", action="store_true", help="print the sweeps' configurations side by side")
    p.add_argument("--folds", help="with --compare: only these folds (e.g. B or BCD)")
    a = p.parse_args(argv)
    if a.compare:
        print(compare(a.sweep_dir, a.folds))
        return
    if len(a.sweep_dir) > 1:
        p.error("several folders need --compare")
    if a.paper:
        path = paper_tables(a.sweep_dir[0])
        print(path.read_text())
        print(f"written: {path}")
        return
    md, csv_path = write_report(a.sweep_dir[0])
    print(md.read_text())
    print(f"written: {md}, {csv_path}")


if __name__ == "__main__":
    main()
