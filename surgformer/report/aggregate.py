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


def aggregate(jobs: list[Job]) -> list[dict]:
    """One row per configuration: folds present, and mean/std over folds of every metric (and of the validation
    metric the run was selected by, under `val`)."""
    groups: dict[str, list[Job]] = {}
    for j in jobs:
        if j.status == "done":
            groups.setdefault(j.config, []).append(j)
    rows = []
    for config, members in groups.items():
        first = members[0].record
        metrics = sorted({m for j in members for m in j.record["metrics"]})
        row = {"config": config, "overrides": members[0].overrides, "task": first.get("task"),
               "arm": first.get("arm"), "data_task": first.get("data_task"),
               "folds": sorted(str(j.record.get("fold")) for j in members), "n_folds": len(members),
               "headline": headline(first), "direction": first.get("direction"), "monitor": first.get("monitor"),
               "mean": {}, "std": {}, "val": None}
        for m in metrics:
            values = [j.record["metrics"][m] for j in members if m in j.record["metrics"]]
            row["mean"][m], row["std"][m] = mean_std(values)
        vals = [j.record.get("validation", {}).get(row["monitor"]) for j in members]
        if row["monitor"] and all(v is not None for v in vals):
            row["val"] = mean_std(vals)[0]
        # the paper's figures are LOUO means on real Suturing: not beside synthetic, LOSO or holdout results
        comparable = first.get("data_root") != "synthetic" and first.get("cv", "louo") == "louo"
        row["paper"] = paper_figures(row["task"], row["arm"]) if comparable else {}
        rows.append(row)
    return rows


def best(rows: list[dict]) -> tuple[dict, str, bool] | None:
    """The configuration a sweep would pick: by the mean validation metric over folds (validation trials of the
    training users) where every row has one, else by the test metric, flagged (a choice made on the test
    users). Returns (row, metric, chosen_on_test)."""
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
    return pick(rows, key=key), metric, on_test
