"""Headline metrics against one override of a sweep (e.g. the context length `model.window_s`), as a table and
a plot: `python -m surgformer.report SWEEP --vs model.window_s` (`--vs A+B`: two overrides as one setting). Rows
that differ in other overrides (e.g. `model.causal`) are separate lines. Below them, every pair of values compared
fold by fold (paired difference, 95% interval, folds where one is better; surgformer.report.paired): an interval
that spans zero is a tie."""

from __future__ import annotations

import math
from pathlib import Path

from surgformer.files import atomic_write_text
from surgformer.report.paired import pairs_table
from surgformer.report.render import short_names


def _x(value: str) -> float:
    """An override's value as a number for the x axis; null/None (no limit: the whole trial) as infinity."""
    try:
        return float(value)
    except ValueError:
        return math.inf


def _order(value: str) -> tuple:
    """A sort key for an override's values: numbers in order, then the empty choice ([], false) before the others
    (so pairs read "other vs none"); a composite key's ("1.5+0.8") part by part."""
    return tuple((_x(v), v not in ("[]", "false", "False"), v) for v in value.split("+"))


def _canonical(value: str) -> str:
    """A number as one text whichever way it was written (1, 1.0), so folders that wrote it differently agree."""
    try:
        return f"{float(value):g}"
    except ValueError:
        return value


def _configured(job_dir: Path, key: str) -> str | None:
    """`key`'s value in a job's config.yaml (or, where it predates the key, its documented default), written as
    an override would be (lists [a,b], null, true)."""
    from omegaconf import OmegaConf

    from surgformer.config import documented_default

    path = job_dir / "config.yaml"
    if not path.is_file():
        return None
    cfg = OmegaConf.load(path)
    value = OmegaConf.select(cfg, key, default="<missing>")
    if value == "<missing>":  # a run made before the key existed did its documented default
        try:
            value = documented_default(cfg, key)
        except (KeyError, TypeError):
            return None
    value = OmegaConf.to_container(value) if OmegaConf.is_config(value) else value
    if isinstance(value, dict):  # a config group's choice (data=jigsaws): not one value to compare
        return None
    if isinstance(value, list):
        return "[" + ",".join(map(str, value)) + "]"
    return "null" if value is None else str(value).lower() if isinstance(value, bool) else str(value)


def versus(rows: list[dict], key: str, metrics: list[str] | None = None) -> tuple[list[str], object]:
    """(markdown lines, figure): each metric's fold mean against `key`, one line per other configuration."""
    import matplotlib.pyplot as plt

    parts = key.split("+")  # several overrides compared as one setting, e.g. a temperature with its margin
    if len(parts) > 1:
        rows = [dict(r, overrides={**{k: v for k, v in r["overrides"].items() if k not in parts},
                                   key: "+".join(r["overrides"][k] for k in parts)})
                for r in rows if all(k in r["overrides"] for k in parts)]
    rows = [r for r in rows if key in r["overrides"]]
    if not rows:
        raise ValueError(f"no configuration of this sweep sets {key}")
    if metrics is None:  # every configuration's headline (online rows have online scores, offline rows offline);
        # a sweep re-scored on its validation trials (surgformer.evaluate --split val) has val/ ones instead
        metrics = list(dict.fromkeys(m for r in rows for m in r["headline"] if m.startswith(("test/", "val/"))))
    metrics = [m for m in metrics if any(m in r["mean"] for r in rows)]
    if not metrics:
        raise ValueError(f"no headline metric (test/ or val/) in the jobs that set {key}")
    # another override written in terms of the key (data.t_obs=${data.t_pred}) moves with it: not another line
    derived = {k for r in rows for k, v in r["overrides"].items()
               if any("${" + part + "}" in v.replace("\\", "") for part in parts)}
    others = [{k: v for k, v in r["overrides"].items() if k != key and k not in derived} for r in rows]
    names, _ = short_names([dict(r, overrides=o) for r, o in zip(rows, others)])
    lines_of = {}
    for name, r in zip(names, rows):
        lines_of.setdefault(name if name != r["config"] else "all", []).append(r)
    xs = sorted({r["overrides"][key] for r in rows}, key=_order)
    out = [f"## {', '.join(metrics)} against {key} (mean over folds)", "",
           "| configuration | " + " | ".join(f"{key}={x}" for x in xs) + " |", "|---|" + "---|" * len(xs)]
    shown = metrics[:6]  # the plot: the first headline metrics, each with its baselines (dashed); the table: all
    fig, axes = plt.subplots(1, len(shown), figsize=(3.2 * len(shown), 3.0), squeeze=False)
    for m, ax in zip(shown, axes[0]):
        for name, members in lines_of.items():
            by_x = {r["overrides"][key]: r for r in members if m in r["mean"]}
            if not by_x:
                continue
            cells = [f"{by_x[x]['mean'][m]:.4f} ± {by_x[x]['std'][m]:.4f} ({by_x[x]['n_folds']})" if x in by_x
                     else "" for x in xs]
            out.append(f"| {name}: {m} | " + " | ".join(cells) + " |")
            pos = [i for i, x in enumerate(xs) if x in by_x]
            ax.plot(pos, [by_x[xs[i]]["mean"][m] for i in pos], marker="o", label="model" if name == "all" else name)
            rest = m.removeprefix("test/")
            for b in sorted({k for r in members for k in r["mean"] if k.startswith("baseline/")
                             and "by_gesture" not in k and k.split("/", 2)[-1] == rest}):
                ax.plot(pos, [by_x[xs[i]]["mean"].get(b, math.nan) for i in pos], ls="--", marker=".",
                        label=f"{b.split('/')[1]}" + ("" if name == "all" else f" ({name})"))
        ax.set_xticks(range(len(xs)), ["whole" if x in ("null", "None") else x for x in xs], fontsize=8)
        ax.set_xlabel(key, fontsize=8)
        ax.set_title(m.removeprefix("test/"), fontsize=9)
    for ax in axes[0]:
        ax.legend(fontsize=6)
    fig.tight_layout()
    out += ["", f"### Paired differences between values of {key} (fold by fold)", ""]
    for name, members in lines_of.items():
        members = sorted(members, key=lambda r: _order(r["overrides"][key]))
        if len(members) > 1:
            out += ([f"{name}:", ""] if name != "all" else []) + pairs_table(
                members, [f"{key}={r['overrides'][key]}" for r in members], metrics,
                monitor=not all(k.startswith("test.") for k in parts)) + [""]
    return out + [""], fig


def write_versus(sweep_dirs, key: str, metrics: list[str] | None = None) -> Path:
    """versus_<key>.md/.png in the first folder, over the jobs of every folder given: a job that does not set
    `key` (a sweep of today's default beside a sweep of another value) takes its value from its config."""
    from surgformer.report.aggregate import aggregate
    from surgformer.report.collect import collect

    dirs = [Path(d) for d in ([sweep_dirs] if isinstance(sweep_dirs, (str, Path)) else sweep_dirs)]
    found = [(d, j) for d in dirs for j in collect(d)]
    if len(dirs) > 1:  # an override one folder sets and another leaves at its config's value: the same setting
        keys = {k for _, j in found for k in j.overrides} - {"cv.fold", "seed"}  # (a group choice: not filled)
        for d, j in found:  # two sweeps may hold jobs of the same name: each job's config is read in its own folder
            for k in keys - set(j.overrides):
                if (value := _configured(d / j.name, k)) is not None:
                    j.overrides[k] = value
            j.overrides = {k: _canonical(v) for k, v in j.overrides.items()}
    jobs = [j for _, j in found]
    lines, fig = versus(aggregate(jobs), key, metrics)
    stem = f"versus_{key.replace('.', '_')}"
    fig.savefig(dirs[0] / f"{stem}.png", dpi=120)
    md = dirs[0] / f"{stem}.md"
    atomic_write_text(md, "\n".join(lines + [f"![against {key}]({stem}.png)", ""]))
    return md
