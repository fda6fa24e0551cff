"""A sweep's report as markdown, CSV and per-gesture plots."""

from __future__ import annotations

import csv
from pathlib import Path

from surgformer.report.aggregate import best
from surgformer.report.collect import Job

NAN = float("nan")


def short_names(rows: list[dict]) -> tuple[list[str], str]:
    """Each configuration named by the overrides that differ between the rows, and the shared ones (stated once);
    a row's own `label` (surgformer.report.compare: its sweep folder) wins."""
    if all("label" in r for r in rows):
        return [r["label"] for r in rows], ""
    keys = sorted({k for r in rows for k in r.get("overrides", {}) if k != "cv.fold" and not k.startswith("hydra")})
    differ = [k for k in keys if len({r.get("overrides", {}).get(k) for r in rows}) > 1]
    shared = [f"{k}={rows[0]['overrides'][k]}" for k in keys if k not in differ and k in rows[0].get("overrides", {})]
    names = [",".join(f"{k}={r['overrides'][k]}" for k in differ if k in r.get("overrides", {})) or r["config"]
             for r in rows]
    return names, ",".join(shared)


def side_by_side(rows: list[dict]) -> list[str]:
    """One line per configuration of a task, its headline metrics as mean ± std over folds."""
    lines = []
    for task in dict.fromkeys(r["task"] for r in rows):
        members = [r for r in rows if r["task"] == task]
        names, shared = short_names(members)
        cols = [m for m in dict.fromkeys(m for r in members for m in r["headline"]) if any(m in r["mean"] for r in
                                                                                         members)]
        lines += [f"## Side by side: {task}", ""]
        if shared:
            lines += [f"Shared by every row: `{shared}`", ""]
        lines += ["| configuration | folds | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
        for name, r in zip(names, members):
            cells = [f"{r['mean'][m]:.4f} ± {r['std'][m]:.4f}" if m in r["mean"] else "" for m in cols]
            n = f"{r['n_folds']} x {r['n_seeds']} seeds" if r.get("n_seeds", 1) > 1 else r["n_folds"]
            lines.append(f"| {name} | {n} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def against_best(row: dict) -> list[str]:
    """The headline of a forecast: each metric against its best baseline, fold by fold, better / tie / worse."""
    from surgformer.report.paired import describe, versus_best

    found = versus_best(row)
    if not found or row["n_folds"] < 2:
        return []
    return ["Against the best baseline of each metric (model - baseline, fold by fold):", "",
            "| metric | model | best baseline | baseline | model - baseline, mean [95% interval], folds where the "
            "model is better: verdict |", "|---|---|---|---|---|",
            *(f"| {v['metric']} | {v['model']:.4f} | {v['baseline']} | {v['base']:.4f} | {describe(v['paired'])} |"
              for v in found), ""]


def against_baselines(row: dict) -> list[str]:
    """Each headline test metric against every baseline scored the same way (baseline/<name>/<same metric>),
    fold by fold: the paired difference with its 95% interval (surgformer/report/paired.py)."""
    from surgformer.report.paired import compare, describe

    out = []
    for m in (m for m in row["headline"] if m.startswith("test/") and m in row["folds_of"]):
        rest = m.removeprefix("test/")
        for b in sorted(k for k in row["folds_of"] if k.startswith("baseline/") and "by_gesture" not in k
                        and k.split("/", 2)[-1] == rest):
            p, name = compare(m, row["folds_of"][b], row["folds_of"][m])
            out.append(f"| {name} | {b.split('/')[1]} | {describe(p)} |")
    if not out or row["n_folds"] < 2:
        return []
    return ["Model against each baseline, fold by fold (model - baseline):", "",
            "| metric | baseline | mean [95% interval], folds where the model is better: verdict |", "|---|---|---|",
            *out, ""]


def gestures(row: dict) -> list[str]:
    return sorted({m.split("/")[2] for m in row["mean"] if m.startswith("test/by_gesture/")}, key=lambda g: int(g[1:]))


def by_gesture_png(i: int) -> str:
    return f"by_gesture_{i}.png"


BASELINES = ("constant_position", "constant_velocity", "damped_velocity")


def gesture_name(row: dict, g: str) -> str:
    """A by-gesture key's gesture (G3) as the dataset names it (the runs' gesture_names), else as it is."""
    names = row.get("gesture_names")
    return names[int(g[1:])] if names and int(g[1:]) < len(names) else g


def by_gesture(row: dict, i: int) -> list[str]:
    """Trajectory error by the gesture performed at the predicted step, mean over folds (plot: plot_by_gesture)."""
    gs, m = gestures(row), row["mean"]
    if not gs:
        return []
    lines = ["By gesture performed at the last predicted step (mean over folds; mm):", "",
             "| gesture | windows | MAE d | RMSE d | constant position MAE d |", "|---|---|---|---|---|"]
    for g in gs:
        lines.append(f"| {gesture_name(row, g)} | {m.get(f'test/by_gesture/{g}/windows', 0):.0f} | "
                     f"{m.get(f'test/by_gesture/{g}/mae_d', NAN):.3f} | "
                     f"{m.get(f'test/by_gesture/{g}/rmse_d', NAN):.3f} | "
                     f"{m.get(f'baseline/by_gesture/{g}/constant_position/mae_d', NAN):.3f} |")
    if any(f"test/by_gesture/{g}/fde" in m for g in gs):
        lines += ["", "FDE (Euclidean error of each tooltip at the last step, mean of both) by gesture, beside the "
                  "trivial baselines:", "", "| gesture | model | " + " | ".join(b.replace("_", " ") for b in BASELINES)
                  + " |", "|---|---|" + "---|" * len(BASELINES)]
        for g in gs:
            base = " | ".join(f"{m.get(f'baseline/by_gesture/{g}/{b}/fde', NAN):.3f}" for b in BASELINES)
            lines.append(f"| {gesture_name(row, g)} | {m.get(f'test/by_gesture/{g}/fde', NAN):.3f} | {base} |")
    shown = "FDE" if any(f"test/by_gesture/{g}/fde" in m for g in gs) else "MAE d"
    return lines + ["", f"![{shown} by gesture]({by_gesture_png(i)})", ""]


def plot_by_gesture(sweep_dir: Path, rows: list[dict]) -> None:
    from surgformer import plots

    for i, row in enumerate(rows):
        gs, m = gestures(row), row["mean"]
        if not gs:
            continue
        metric = "fde" if any(f"test/by_gesture/{g}/fde" in m for g in gs) else "mae_d"
        bars = {"model": [m.get(f"test/by_gesture/{g}/{metric}", NAN) for g in gs]}
        for b in BASELINES:
            if any(f"baseline/by_gesture/{g}/{b}/{metric}" in m for g in gs):
                bars[b.replace("_", " ")] = [m.get(f"baseline/by_gesture/{g}/{b}/{metric}", NAN) for g in gs]
        fig = plots.per_gesture_errors(
            [int(g[1:]) for g in gs], bars, [round(m.get(f"test/by_gesture/{g}/windows", 0)) for g in gs],
            metric.upper().replace("_", " "),
            f"{row['data_task']} ({row['arm']}), mean over {row['n_folds']} fold(s); n: windows per fold",
            row.get("gesture_names"))
        fig.savefig(sweep_dir / by_gesture_png(i), dpi=120)
        plots.plt.close(fig)


def pool_line(row: dict) -> list[str]:
    """What the run learnt from besides its own task's training trials (data.pool) and how many models."""
    out = []
    if row.get("pool"):
        p = row["pool"]
        tasks = ", ".join(f"{t} {n} trials" for t, n in p["tasks"].items())
        out.append(f"trained on {tasks} (first fold; {p['mode']}{', task input' if p.get('task_input') else ''})")
    if row.get("ensemble", 1) > 1:
        out.append(f"an ensemble of {row['ensemble']} models (metrics.json `members`: each alone)")
    return ["", *out] if out else []


def markdown(sweep_dir: Path, jobs: list[Job], rows: list[dict]) -> str:
    lines = [f"# Sweep report: {sweep_dir}", ""]
    counts = {s: sum(j.status == s for j in jobs) for s in ("done", "failed", "skipped", "missing")}
    lines.append("jobs: " + ", ".join(f"{n} {s}" for s, n in counts.items()))
    lines.append("")
    if len(rows) > 1:
        lines += side_by_side(rows)
    for i, row in enumerate(rows):
        lines += [f"## {row['config']}", "",
                  f"{row['task']} on {row['data_task']} ({row['arm']}), {row['n_folds']} fold(s): "
                  f"{', '.join(row['folds'])}", *pool_line(row), "",
                  "| metric | mean | std | paper (Suturing) |", "|---|---|---|---|"]
        cols = [m for m in row["headline"] if m in row["mean"]]
        for m in cols:
            paper = row["paper"].get(m)
            lines.append(f"| {m} | {row['mean'][m]:.4f} | {row['std'][m]:.4f} | {'' if paper is None else paper} |")
        seeds = f" (mean of {row['n_seeds']} seeds)" if row.get("n_seeds", 1) > 1 else ""
        lines += ["", f"| fold{seeds} | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
        for fold in row["folds"]:
            vals = [f"{row['folds_of'].get(m, {}).get(fold, NAN):.4f}" for m in cols]
            lines.append(f"| {fold} | " + " | ".join(vals) + " |")
        lines.append("")
        lines += against_best(row)
        lines += against_baselines(row)
        lines += by_gesture(row, i)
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
    lines += best_lines(rows)
    return "\n".join(lines)


def best_lines(rows: list[dict]) -> list[str]:
    chosen = best(rows)
    if not chosen:
        return []
    row, metric, on_test = chosen
    if on_test:
        return [f"Best configuration by {metric}, chosen on the test data (no validation metric recorded; "
                f"optimistic): `{row['config']}` ({row['mean'][metric]:.4f})", ""]
    top = row.get("kept_over", row)
    lines = [f"Best configuration by {metric} (mean over folds on the validation trials of the training users, "
             f"never the test users): `{top['config']}` ({top['val']:.4f})"]
    if row.get("ties"):
        from surgformer.report.paired import describe

        lines += [f"- tied with `{r['config']}` ({r['val']:.4f}): paired difference {describe(p)}"
                  for r, p in row["ties"]]
        if "kept_over" in row:
            lines.append(f"- a tie keeps the simpler model: `{row['config']}` ({row['n_params']} parameters against "
                         f"{top['n_params']})")
    test = next((m for m in row["headline"] if m.startswith("test/")), None)
    by_test = best([dict(r, val=None) for r in rows])
    if by_test and test:
        lines.append(f"Best configuration by {by_test[1]}, chosen on the test data (optimistic; for reference only): "
                     f"`{by_test[0]['config']}` ({by_test[0]['mean'][by_test[1]]:.4f})")
    return lines + [""]


def write_csv(path: Path, jobs: list[Job], rows: list[dict]) -> None:
    metrics = sorted({m for r in rows for m in r["mean"]})
    with open(path, "w", newline="") as f:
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
