"""The paper's three tables (recognition, prediction, trajectory) with our LOUO means beside its figures, from
the five `paper_*` sweeps that `make reproduce` writes."""

from __future__ import annotations

from pathlib import Path

from surgformer import paper
from surgformer.files import atomic_write_text
from surgformer.metrics import AXES
from surgformer.report.aggregate import aggregate
from surgformer.report.collect import collect

PAPER_ROWS = ["recog_mtm", "recog_psm", "pred_mtm", "pred_psm", "traj_psm"]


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


def _paper_acc(task: str, arm: str) -> str:
    return f"{100 * paper.TRANSFORMER[(task, arm)]['test/acc']:.1f}%"


def paper_tables(out_dir: str | Path) -> Path:
    """out_dir/paper_tables.md from out_dir/paper_<row>/ (each sweep's own report is written too). Kept whole: the
    paper's three tables in its order, each a few lines."""
    from surgformer.report.write import write_report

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
    lines += [f"| {n} | {src} | {a:.1f}% |" for n, src, a in paper.PEERS["recog"]]
    lines += [f"| Transformer (paper) | MTMs | {_paper_acc('gesture_recog', 'mtm')} |",
              f"| Transformer (paper) | PSMs | {_paper_acc('gesture_recog', 'psm')} |",
              f"| **surgformer** | MTMs | {acc('recog_mtm')} |", f"| **surgformer** | PSMs | {acc('recog_psm')} |", ""]
    for name in ("recog_mtm", "recog_psm"):
        r = rows.get(name)
        if r and "test/acc_teacher_forced" in r["mean"]:
            lines.append(f"Teacher-forced accuracy ({name[-3:].upper()}; the decoder fed true previous labels, "
                         f"not an end-to-end figure): {100 * r['mean']['test/acc_teacher_forced']:.1f}%.")
    lines += _baseline_lines(rows, ("recog_mtm", "recog_psm"), ("baseline/majority/acc",))
    lines += ["", "## Gesture prediction, 1 s ahead (10 Hz; the decoder fed ground-truth current gestures, "
              "as in the paper)", "", "| | data sources | accuracy |", "|---|---|---|"]
    lines += [f"| {n} | {src} | {a:.1f}% |" for n, src, a in paper.PEERS["pred"]]
    lines += [f"| Transformer (paper) | MTMs | {_paper_acc('gesture_pred', 'mtm')} |",
              f"| Transformer (paper) | PSMs | {_paper_acc('gesture_pred', 'psm')} |",
              f"| **surgformer** | MTMs | {acc('pred_mtm')} |", f"| **surgformer** | PSMs | {acc('pred_psm')} |", ""]
    lines += _baseline_lines(rows, ("pred_mtm", "pred_psm"), ("baseline/majority/acc", "baseline/previous_gesture/acc",
                                                              "baseline/grammar/acc"))
    lines += ["", "## Trajectory prediction, PSM, 1 s ahead, last step, mm (the decoder fed ground-truth future "
              "gestures, as in the paper)", "", "| | metric | " + " | ".join(AXES) + " |",
              "|---|---|" + "---|" * len(AXES)]
    r = rows.get("traj_psm")
    for metric in ("rmse", "mae"):
        lines.append(f"| daVinciNet | {metric.upper()} | "
                     + " | ".join(f"{v:.2f}" for v in paper.DAVINCINET_TRAJECTORY[metric]) + " |")
        lines.append(f"| Transformer (paper) | {metric.upper()} | "
                     + " | ".join(f"{v:.2f}" for v in paper.TRAJECTORY[metric]) + " |")
        ours = " | ".join(f"{r['mean'][f'test/{metric}_{a}']:.2f}" for a in AXES) if r else " | ".join(["not run"] * 8)
        lines.append(f"| **surgformer** | {metric.upper()} | {ours} |")
    if r:
        lines += ["", "Trivial baselines on the same test windows (MAE d, mean of both arms): constant position "
                  f"{r['mean']['baseline/constant_position/mae_d']:.2f} mm, constant velocity "
                  f"{r['mean']['baseline/constant_velocity/mae_d']:.2f} mm; "
                  f"surgformer {r['mean']['test/mae_d']:.2f} mm."]
        if "test/fde" in r["mean"]:
            lines += ["", "FDE (Euclidean error of each tooltip at the last step, mean of both; the paper reports "
                      f"none): surgformer {r['mean']['test/fde']:.2f} mm, constant position "
                      f"{r['mean'].get('baseline/constant_position/fde', float('nan')):.2f} mm, damped constant "
                      f"velocity {r['mean'].get('baseline/damped_velocity/fde', float('nan')):.2f} mm."]
    path = out_dir / "paper_tables.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path
