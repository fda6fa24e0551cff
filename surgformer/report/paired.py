"""Comparisons that are not noise: two configurations compared fold by fold (the same test user, the same
validation trials), as the mean paired difference with a 95% t interval and "better on k of n folds". A
difference whose interval spans zero is a tie. Seeds of one fold are averaged first, so a fold counts once."""

from __future__ import annotations

import math

# two-sided 95% quantiles of Student's t by degrees of freedom (beyond 30: the normal's 1.96)
T975 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
        2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042]
ERRORS = ("loss", "mae", "rmse", "ade", "fde", "nll", "ece", "error")


def lower_is_better(metric: str) -> bool:
    return any(e in metric for e in ERRORS)


def t975(df: int) -> float:
    return T975[df - 1] if 1 <= df <= len(T975) else 1.96


def paired(a: dict[str, float], b: dict[str, float], lower_better: bool = False) -> dict:
    """b against a over the folds both have: mean difference b - a, its 95% t interval, the folds on which b is
    better, and the verdict ("tie" when the interval spans zero; no interval from one fold)."""
    folds = sorted(set(a) & set(b))
    d = [b[f] - a[f] for f in folds]
    n = len(d)
    if n == 0:
        return {"n": 0, "mean": math.nan, "lo": math.nan, "hi": math.nan, "better": 0, "verdict": "no common fold"}
    mean = sum(d) / n
    half = t975(n - 1) * math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1) / n) if n > 1 else math.nan
    better = sum((x < 0) if lower_better else (x > 0) for x in d)
    if n < 2:
        verdict = "one fold: no interval"
    elif mean - half <= 0 <= mean + half:
        verdict = "tie"
    else:
        verdict = "better" if (mean < 0) == lower_better else "worse"
    return {"n": n, "mean": mean, "lo": mean - half, "hi": mean + half, "better": better, "verdict": verdict}


def compare(metric: str, a: dict[str, float], b: dict[str, float]) -> tuple[dict, str]:
    """paired(a, b) judged the way `metric` is: lower or higher is better, and a region's coverage (coverage@L)
    is right when it is its level, so there the distances to L% are compared. Also the metric's name as shown."""
    if "coverage@" in metric:
        level = int(metric.rsplit("@", 1)[1]) / 100
        return (paired(*({f: abs(x - level) for f, x in d.items()} for d in (a, b)), lower_better=True),
                f"{metric}: distance to {level:g}")
    return paired(a, b, lower_is_better(metric)), metric


def describe(p: dict) -> str:
    if p["n"] < 2:
        return f"{p['mean']:+.4f} ({p['verdict']})"
    return (f"{p['mean']:+.4f} [{p['lo']:+.4f}, {p['hi']:+.4f}], better on {p['better']} of {p['n']} folds: "
            f"{p['verdict']}")


def pairs_table(rows: list[dict], names: list[str], metrics: list[str], monitor: bool = True) -> list[str]:
    """Markdown: every pair of rows (the later against the earlier), each metric's paired difference over folds.
    Validation (`val:`, what choices are made on; monitor=False: not, for rows that differ only in test-time
    options, whose training and so its monitor are one) first, then the test metrics."""
    lines = ["| b vs a | metric | b - a, mean [95% interval], folds where b is better: verdict |", "|---|---|---|"]
    for i, a in enumerate(rows):
        for j in range(i + 1, len(rows)):
            b = rows[j]
            # (a sweep re-scored on its validation trials has the monitor among its metrics, with the options)
            if monitor and a.get("monitor") and a["monitor"] not in metrics and a.get("val_folds") and b.get(
                    "val_folds"):
                p = paired(a["val_folds"], b["val_folds"], a.get("direction") == "minimize")
                lines.append(f"| {names[j]} vs {names[i]} | val: {a['monitor']} | {describe(p)} |")
            for m in metrics:
                if m in a["folds_of"] and m in b["folds_of"]:
                    p, name = compare(m, a["folds_of"][m], b["folds_of"][m])
                    lines.append(f"| {names[j]} vs {names[i]} | {name} | {describe(p)} |")
    return lines


def versus_best(row: dict) -> list[dict]:
    """Each forecast metric of an aggregated row against its best baseline (the task's `rivals` in metrics.json:
    metric -> the baselines it must beat; the one with the better mean over folds is compared), fold by fold:
    [{metric, baseline, model, base (their means), paired}]. Kept in the order the task lists them."""
    out = []
    for metric, names in (row.get("rivals") or {}).items():
        model = row["folds_of"].get(metric)
        rest = metric.removeprefix("test/")
        found = {n: row["folds_of"].get(f"baseline/{n}/{rest}") for n in names}
        found = {n: v for n, v in found.items() if v}
        if not model or not found:
            continue
        lower = lower_is_better(metric)
        mean = {n: sum(v.values()) / len(v) for n, v in found.items()}
        name = (min if lower else max)(mean, key=mean.get)
        out.append({"metric": metric, "baseline": name, "model": sum(model.values()) / len(model),
                    "base": mean[name], "paired": paired(found[name], model, lower)})
    return out
