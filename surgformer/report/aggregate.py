"""Folds of one configuration combined: mean and standard deviation over folds of every metric."""

from __future__ import annotations

import math

from surgformer.paper import paper_figures
from surgformer.report.collect import Job


def mean_std(values: list[float]) -> tuple[float, float]:
    n = len(values)
    mean = sum(values) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
    return mean, std


def headline(record: dict) -> list[str]:
    """The metrics a run's task shows first (its record says; older records: every test and baseline metric)."""
    if record.get("headline"):
        return list(record["headline"])
    return sorted(k for k in record.get("metrics", {})
                  if k.startswith(("test/", "baseline/")) and "by_gesture" not in k)


def rivals(task: str | None) -> dict:
    """The task's forecast metrics and the baselines each must beat, for a record written before it said."""
    from surgformer.tasks import TASKS

    return {k: list(v) for k, v in getattr(TASKS.get(task), "RIVALS", {}).items()}


def _per_fold(by_fold: dict[str, list[Job]], value) -> dict[str, float]:
    """fold -> mean over its jobs (seeds) of value(job); a fold where a job lacks the value is left out."""
    out = {}
    for fold, js in by_fold.items():
        vals = [v for v in map(value, js) if v is not None]
        if len(vals) == len(js):
            out[fold] = sum(vals) / len(vals)
    return out


def aggregate(jobs: list[Job]) -> list[dict]:
    """One row per configuration: folds present, and mean/std over folds of every metric (and of the validation
    metric the run was selected by, under `val`). Seeds of one fold (a `seed=1,2,3` sweep) are averaged first:
    a fold counts once, `folds_of` keeps each metric's per-fold values for paired comparisons."""
    groups: dict[str, list[Job]] = {}
    for j in jobs:
        if j.status == "done":
            groups.setdefault(j.config, []).append(j)
    rows = []
    for config, members in groups.items():
        first = members[0].record
        by_fold: dict[str, list[Job]] = {}
        for j in members:
            by_fold.setdefault(str(j.record.get("fold")), []).append(j)

        metrics = sorted({m for j in members for m in j.record["metrics"]})
        row = {"config": config, "overrides": {k: v for k, v in members[0].overrides.items() if k != "seed"},
               "task": first.get("task"), "arm": first.get("arm"), "data_task": first.get("data_task"),
               "folds": sorted(by_fold), "n_folds": len(by_fold), "n_seeds": max(len(js) for js in by_fold.values()),
               "headline": headline(first), "direction": first.get("direction"), "monitor": first.get("monitor"),
               "mean": {}, "std": {}, "folds_of": {}, "val": None, "val_folds": {},
               "n_params": first.get("n_params"), "pool": first.get("pool"), "ensemble": first.get("ensemble") or 1,
               "rivals": first.get("rivals") or rivals(first.get("task")), "gesture_names": first.get("gesture_names")}
        for m in metrics:
            row["folds_of"][m] = _per_fold(by_fold, lambda j, m=m: j.record["metrics"].get(m))
            if row["folds_of"][m]:
                row["mean"][m], row["std"][m] = mean_std(list(row["folds_of"][m].values()))
        if row["monitor"]:
            mon = row["monitor"]
            row["val_folds"] = _per_fold(by_fold, lambda j, mon=mon: (j.record.get("validation") or {}).get(mon))
            if len(row["val_folds"]) == len(by_fold):
                row["val"] = mean_std(list(row["val_folds"].values()))[0]
        # the paper's figures are LOUO means on real Suturing: not beside synthetic, LOSO or holdout results
        comparable = first.get("data_root") != "synthetic" and first.get("cv", "louo") == "louo"
        row["paper"] = paper_figures(row["task"], row["arm"]) if comparable else {}
        rows.append(row)
    return rows


def best(rows: list[dict]) -> tuple[dict, str, bool] | None:
    """The configuration a sweep would pick: by the mean validation metric over folds (validation trials of the
    training users) where every row has one, else by the test metric, flagged (a choice made on the test
    users). Returns (row, metric, chosen_on_test). On validation, a row whose paired difference from the best
    spans zero is a tie, and of the tied rows the one with the fewest parameters is kept (the simpler model);
    the returned row's `ties` lists them with their paired comparison."""
    from surgformer.report.paired import paired

    if not rows:
        return None
    if all(r["val"] is not None for r in rows) and rows[0]["monitor"]:
        metric, key, on_test = rows[0]["monitor"], lambda r: r["val"], False
    else:
        metric = next((m for m in rows[0]["headline"] if m.startswith("test/")), None)
        cands = [r for r in rows if metric in r["mean"]]
        if not cands:
            return None
        rows, key, on_test = cands, lambda r: r["mean"][metric], True
    # records older than the `direction` field: errors are minimised, accuracies maximised
    direction = rows[0].get("direction") or ("minimize" if any(e in metric for e in ("mae", "rmse", "de"))
                                             else "maximize")
    pick = max if direction == "maximize" else min
    top = pick(rows, key=key)
    if on_test:
        return top, metric, on_test
    ties = [(r, paired(top["val_folds"], r["val_folds"], direction == "minimize")) for r in rows if r is not top]
    ties = [(r, p) for r, p in ties if p["verdict"] == "tie"]
    tied = [top] + [r for r, _ in ties]
    if len(tied) > 1 and all(r.get("n_params") for r in tied):
        simplest = min(tied, key=lambda r: r["n_params"])
        if simplest["n_params"] < top["n_params"]:  # ties: compared with the best by mean, as chosen
            return dict(simplest, ties=ties, kept_over=top), metric, on_test
    return dict(top, ties=ties), metric, on_test
