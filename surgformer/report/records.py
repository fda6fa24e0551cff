"""Results kept as records: one JSON file per table in results/ (what was run, on what data, machine, date and
commit, and each row's figures, per fold where kept), rendered into the docs' tables by one command:

    python -m surgformer.report --tables results          # rewrite the marked tables of README.md and docs/
    python -m surgformer.report --tables results --check  # exit 1 where a doc differs from its records
    python -m surgformer.report SWEEP --record results/NAME.json --row ID --label "..."   # a sweep as a row
    python -m surgformer.report SWEEP --record results/NAME.json --rivals --label TITLE  # against the baselines

`<!-- options: TASK -->` ... `<!-- /options -->` is filled with the task's options (its dataclass) the same way,
`<!-- bench: streaming -->` ... `<!-- /bench -->` with the streaming benchmark's line (bench/streaming.json).
A doc marks where a table goes with `<!-- record: NAME -->` ... `<!-- /record -->`; `<!-- record: NAME
rows=a,b columns=test/acc,test/trial/edit -->` (on one line or more) shows only those rows and columns, one
number per cell (README's small tables); `<!-- record: A+B ... -->` one table of several records' rows (their
columns the same: a task's forecasts, prediction and trajectory)."""

from __future__ import annotations

import datetime
import json
import math
import platform
import re
import subprocess
import textwrap
from pathlib import Path

from surgformer.files import atomic_write_text

FIELDS = ("title", "data", "command", "machine", "date", "commit", "columns", "rows")
MARK = re.compile(r"<!-- record: (?P<name>[\w+-]+)(?P<opts>[^>]*?) -->\n.*?<!-- /record -->", re.S)
BENCH = re.compile(r"<!-- bench: streaming -->\n.*?<!-- /bench -->", re.S)  # README's line from bench/streaming.json
OPTIONS = re.compile(r"<!-- options: (?P<task>\w+) -->\n.*?<!-- /options -->", re.S)  # a task's options table


def load(folder: str | Path) -> dict[str, dict]:
    """Every record in `folder`, by name; ValueError naming the file and the field a record lacks."""
    out = {}
    for path in sorted(Path(folder).glob("*.json")):
        try:
            rec = json.loads(path.read_text())
        except ValueError as e:
            raise ValueError(f"{path}: not a JSON record ({e})") from None
        missing = [k for k in FIELDS if k not in rec]
        if missing:
            raise ValueError(f"{path}: a record needs {', '.join(missing)}")
        keys = {c["key"] for c in rec["columns"]}
        for row in rec["rows"]:
            if "id" not in row or "label" not in row:
                raise ValueError(f"{path}: every row needs an id and a label ({row})")
            if unknown := set(row.get("values", {})) - keys:
                raise ValueError(f"{path}: row {row['id']} has values for no column: {sorted(unknown)}")
        out[path.stem] = rec
    return out


def cell(value, fmt: str) -> str:
    """One table cell: a number, [mean, sd], a paired difference {d, lo, hi, better, of, verdict}, or text."""
    if value is None:
        return ""
    if isinstance(value, str):
        return value
    if isinstance(value, dict):  # a paired difference against the default, over folds
        sign = lambda x: f"{x:+.{digits(fmt)}f}"  # noqa: E731
        scale = 100 if fmt == "pct" else 1
        return (f"{sign(value['d'] * scale)} [{sign(value['lo'] * scale)}, {sign(value['hi'] * scale)}], "
                f"{value['better']} of {value['of']}: {value['verdict']}")
    if isinstance(value, list):
        return f"{cell(value[0], fmt)} ± {cell(value[1], fmt)}"
    if not math.isfinite(value):
        return "n/a"
    return f"{value * (100 if fmt == 'pct' else 1):.{digits(fmt)}f}"


def digits(fmt: str) -> int:
    return {"pct": 1, "f1": 1, "f2": 2, "f3": 3, "f0": 0}.get(fmt, 2)


def render(rec: dict, rows: list[str] | None = None, columns: list[str] | None = None, spread: bool = True) -> str:
    """The record as a Markdown table; `rows` / `columns`: only those (by id / key); spread=False: means alone
    (one number per cell)."""
    cols = [c for c in rec["columns"] if columns is None or c["key"] in columns]
    shown = [r for r in rec["rows"] if rows is None or r["id"] in rows]
    if rows is not None and (absent := set(rows) - {r["id"] for r in shown}):
        raise ValueError(f"record {rec['title']!r} has no rows {sorted(absent)}")
    lines = [f"| {rec.get('first', 'setting')} | " + " | ".join(c["name"] for c in cols) + " |",
             "|---" * (len(cols) + 1) + "|"]
    for r in shown:
        label = f"**{r['label']}**" if r.get("role") == "default" else r["label"]
        label = f"*{label}*" if r.get("role") == "paper" else label
        values = r.get("values", {})
        shown_values = [values.get(c["key"]) for c in cols]
        if not spread:
            shown_values = [v[0] if isinstance(v, list) else v for v in shown_values]
        lines.append(f"| {label} | " + " | ".join(cell(v, c.get("format", "f2")) for v, c in zip(shown_values, cols))
                     + " |")
    return "\n".join(lines)


def provenance(name: str, rec: dict) -> str:
    return (f"Record `results/{name}.json`: {rec['data']}; {rec['machine']}, {rec['date']}, commit "
            f"{rec['commit']}." + (f" {rec['note']}" if rec.get("note") else ""))


def block(name: str, rec: dict, opts: str) -> str:
    """What stands between a doc's markers: the table (full: with its command and provenance)."""
    o = dict(re.findall(r"(\w+)=(\S+)", opts))
    rows, columns = (o[k].split(",") if k in o else None for k in ("rows", "columns"))
    if rows is not None or columns is not None:  # an excerpt (README): the table alone, one number per cell
        return render(rec, rows, columns, spread=False)
    table = render(rec, rows, columns)
    return f"```bash\n{rec['command'].strip()}\n```\n\n{table}\n\n{provenance(name, rec)}"


def update(folder: str | Path, root: str | Path = ".", check: bool = False) -> list[Path]:
    """Rewrite every marked table of README.md and docs/ from the records; the docs that changed (or, with
    check, that would change). A marker naming no record is a ValueError."""
    records, root, changed = load(folder), Path(root), []
    def fill(m, doc):
        name, opts = m.group("name"), m.group("opts")
        for part in name.split("+"):
            if part not in records:
                raise ValueError(f"{doc}: the marker names no record results/{part}.json")
        if "+" in name and not re.search(r"(rows|columns)=", opts):
            raise ValueError(f"{doc}: {name}: joined records make an excerpt (rows= or columns=): each keeps its "
                             "own provenance in its full table")
        rec = joined([records[p] for p in name.split("+")], f"{doc}: {name}")
        return f"<!-- record: {name}{opts} -->\n{block(name, rec, opts)}\n<!-- /record -->"

    for doc in [root / "README.md", *sorted((root / "docs").glob("*.md"))]:
        if not doc.is_file():
            continue
        text = doc.read_text()
        new = MARK.sub(lambda m, doc=doc: fill(m, doc), text)
        new = OPTIONS.sub(options_table, new)
        new = BENCH.sub(lambda m: bench_line(root, m.group(0)), new)
        if new != text:
            changed.append(doc)
            if not check:
                atomic_write_text(doc, new)
    return changed


def joined(recs: list[dict], where: str) -> dict:
    """Several records as one table: the first's fields, every record's rows; the same columns required. The
    first column is named by what the records' share (their `first` up to a comma: the data task)."""
    if len(recs) == 1:
        return recs[0]
    keys = [[c["key"] for c in r["columns"]] for r in recs]
    if any(k != keys[0] for k in keys):
        raise ValueError(f"{where}: records joined in one table need the same columns, got {keys}")
    heads = {r.get("first", "setting").split(",")[0] for r in recs}
    return {**recs[0], "first": heads.pop() if len(heads) == 1 else "setting",
            "rows": [row for r in recs for row in r["rows"]]}


def bench_line(root: Path, text: str) -> str:
    """README's streaming line from bench/streaming.json (`make bench`); as it stands where there is none."""
    from surgformer.bench_streaming import summary_line

    path = root / "bench" / "streaming.json"
    if not path.is_file():
        return text
    rec = json.loads(path.read_text())
    return f"<!-- bench: streaming -->\n{textwrap.fill(summary_line(rec), 110)}\n<!-- /bench -->"


def options_table(m) -> str:
    from surgformer.tasks import TASKS

    task = m.group("task")
    if task not in TASKS:
        raise ValueError(f"<!-- options: {task} -->: no such task (tasks: {', '.join(TASKS)})")
    return f"<!-- options: {task} -->\n{TASKS[task].OPTIONS.table()}\n<!-- /options -->"


def commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def machine() -> str:
    import torch

    return (f"{platform.machine()}, {torch.get_num_threads()} threads, torch {torch.__version__}, Python "
            f"{platform.python_version()}" + (", CUDA" if torch.cuda.is_available() else ", CPU"))


def record_sweep(sweeps, path: str | Path, row: str, label: str, command: str | None = None) -> dict:
    """A sweep's jobs (one per fold; or several sweeps' that split the folds between them) as the row `row` of
    the record at `path` (made if absent; a row of that id replaced, its role kept): every column's metric as
    mean and sample sd over folds, and each fold's value."""
    from surgformer.checkpoints import finished_runs

    sweeps = [sweeps] if isinstance(sweeps, (str, Path)) else list(sweeps)
    jobs = [json.loads((r / "metrics.json").read_text()) for s in sweeps for r in finished_runs(s)]
    if not jobs:
        raise ValueError(f"{', '.join(map(str, sweeps))}: no finished runs to record")
    path = Path(path)
    rec = json.loads(path.read_text()) if path.is_file() else {
        "title": path.stem, "data": f"{jobs[0]['data_task']}, {jobs[0]['cv']}", "command": command or "",
        "columns": [{"key": k, "name": k, "format": "f2"} for k in jobs[0]["headline"][:4]], "rows": []}
    folds = {str(j.get("fold")): j["metrics"] for j in jobs}
    values, per_fold = {}, {}
    for c in rec["columns"]:
        xs = [m[c["key"]] for m in folds.values() if c["key"] in m]
        if xs:
            mean = sum(xs) / len(xs)
            sd = math.sqrt(sum((x - mean) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else 0.0
            values[c["key"]] = [round(mean, 6), round(sd, 6)]
            per_fold[c["key"]] = {f: round(m[c["key"]], 6) for f, m in folds.items() if c["key"] in m}
    new = {"id": row, "label": label, "folds": sorted(folds), "values": values, "per_fold": per_fold}
    old = next((r for r in rec["rows"] if r["id"] == row), None)
    if old is not None and "role" in old:
        new["role"] = old["role"]
    rec["rows"] = [new if r is old else r for r in rec["rows"]] + ([new] if old is None else [])
    rec.update(machine=machine(), date=datetime.date.today().isoformat(), commit=commit(),
               command=command or rec["command"])
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(rec, indent=1) + "\n")
    return rec


# the cascade's record (results/<task>_cascade.json): its columns, and each row's metric per column
CASCADE = {"recog": ("recognition window acc %", "pct"), "pred": ("prediction all steps %", "pct"),
           "next": ("next gesture %", "pct"), "fde": ("trajectory FDE mm", "f2"), "mae_d": ("MAE d mm", "f2")}
CASCADE_ROWS = {
    "gt": ("ground truth (each task alone)", "default", {
        "recog": "recog/end_to_end/acc", "pred": "pred/gt_fed/acc", "next": "pred/gt_fed/next/acc",
        "fde": "traj/gt_fed/fde", "mae_d": "traj/gt_fed/mae_d"}),
    "est": ("estimates (end to end)", "alternative", {
        "recog": "recog/end_to_end/acc", "pred": "pred/estimate_fed/acc", "next": "pred/estimate_fed/next/acc",
        "fde": "traj/estimate_fed/fde", "mae_d": "traj/estimate_fed/mae_d"}),
    "est_base": ("baselines fed the estimates: hold its label, the grammar, damped constant velocity", "baseline", {
        "pred": "pred/baseline/hold_estimate/acc", "next": "pred/estimate_fed/baseline/grammar/next/acc",
        "fde": "traj/baseline/damped_velocity/fde", "mae_d": "traj/baseline/damped_velocity/mae_d"})}


def record_cascade(out: str | Path, path: str | Path, command: str) -> dict:
    """A cascade's folds (`python -m surgformer.cascade --out OUT`) as the record at `path`: per stage, fed the
    ground truth and fed the previous stage's estimates, the baselines fed the same estimates, and the
    estimates against those baselines fold by fold (accuracies in points)."""
    from surgformer.report.paired import describe, paired

    runs = [json.loads(f.read_text()) for f in sorted(Path(out).glob("cv.fold=*/metrics.json"))]
    if not runs:
        raise ValueError(f"{out}: no cascade fold (cv.fold=*/metrics.json)")
    folds = [str(r["fold"]) for r in runs]
    per = {key: {str(r["fold"]): r["metrics"][key] for r in runs if key in r["metrics"]}
           for _, _, keys in CASCADE_ROWS.values() for key in keys.values()}
    rows = [{"id": rid, "label": label, "role": role, "folds": folds,
             "values": {c: round(sum(per[k].values()) / len(per[k]), 6) for c, k in keys.items() if per[k]}}
            for rid, (label, role, keys) in CASCADE_ROWS.items()]
    est, base = CASCADE_ROWS["est"][2], CASCADE_ROWS["est_base"][2]
    pairs = {}
    for c in base:
        p = paired(per[base[c]], per[est[c]], lower_better=c in ("fde", "mae_d"))
        scale, digits = (100, 1) if CASCADE[c][1] == "pct" else (1, 2)
        pairs[c] = (f"{scale * p['mean']:+.{digits}f} [{scale * p['lo']:+.{digits}f}, {scale * p['hi']:+.{digits}f}]"
                    f": {p['verdict']}") if p["n"] > 1 else describe(p)
    rows.append({"id": "paired", "label": f"estimates against the baselines fed the same (model - baseline [95%], "
                 f"{len(runs)} folds)", "role": "alternative", "folds": folds, "values": pairs})
    task, arm = runs[0]["data_task"], runs[0]["arm"]
    rec = {"title": f"The three tasks end to end, {task} LOUO", "first": "fed",
           "data": f"JIGSAWS {task}, LOUO, {len(runs)} folds, {arm.upper()}; each stage fed the previous stage's "
                   "estimates (the recogniser's online labels, the predictor's forecasts); baselines fed the same "
                   "estimates; the shipped defaults (each run calibrated on its validation trials), the trajectory "
                   "model one MS-TCN",
           "command": command, "machine": machine(), "date": datetime.date.today().isoformat(), "commit": commit(),
           "columns": [{"key": k, "name": n, "format": f} for k, (n, f) in CASCADE.items()], "rows": rows}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(Path(path), json.dumps(rec, indent=1) + "\n")
    return rec


SHOWN = {"test/acc": "all steps", "test/change/acc": "change windows", "test/next/acc": "next gesture",
         "test/time_to_change/mae_s": "time to change, s", "test/change_prob/ece": "ECE of a change",
         "test/fde": "FDE mm", "test/ade": "ADE mm"}  # a forecast metric's name in the tables


def record_rivals(sweeps, path: str | Path, title: str, command: str) -> dict:
    """A forecast sweep (one configuration, one job per fold; or several sweeps of it that split the folds
    between them) against the best baseline of each metric (report/paired.versus_best) as the record at `path`:
    one row per metric, the model's and the baseline's mean over folds and their paired difference."""
    from surgformer.report.aggregate import aggregate
    from surgformer.report.collect import collect
    from surgformer.report.paired import versus_best

    dirs = [sweeps] if isinstance(sweeps, (str, Path)) else list(sweeps)
    jobs = [j for d in dirs for j in collect(d) if j.status == "done"]
    if len(dirs) > 1:  # one configuration run as several sweeps: pooled by fold, each fold once
        folds = [j.overrides.get("cv.fold") for j in jobs]
        if len(set(folds)) != len(folds):
            raise ValueError(f"{', '.join(map(str, dirs))}: a fold appears in more than one of them")
        for j in jobs:
            j.overrides = {"cv.fold": j.overrides.get("cv.fold")}
    rows = aggregate(jobs)
    found = versus_best(rows[0]) if len(rows) == 1 else []
    if not found:
        raise ValueError(f"{', '.join(map(str, dirs))}: needs one configuration of a task with rivals (gesture_pred, "
                         f"traj_pred), found {len(rows)}")
    row = rows[0]
    rec = {"title": title, "first": f"{row['data_task']}, {row['task']}",
           "data": f"{row['data_task']} ({row['arm']}), {jobs[0].record.get('cv', 'louo').upper()}, {row['n_folds']} "
                   f"folds: {''.join(row['folds'])}",
           "command": command,
           "columns": [{"key": "model", "name": "model", "format": "f3"},
                       {"key": "baseline", "name": "best baseline", "format": "text"},
                       {"key": "base", "name": "baseline", "format": "f3"},
                       {"key": "paired", "name": "model - baseline [95%], folds better", "format": "f3"}],
           "rows": [{"id": v["metric"], "label": SHOWN.get(v["metric"], v["metric"].removeprefix("test/")),
                     "values": {"model": round(v["model"], 6), "baseline": v["baseline"], "base": round(v["base"], 6),
                                "paired": {"d": round(v["paired"]["mean"], 6), "lo": round(v["paired"]["lo"], 6),
                                           "hi": round(v["paired"]["hi"], 6), "better": v["paired"]["better"],
                                           "of": v["paired"]["n"], "verdict": v["paired"]["verdict"]}},
                     "per_fold": {"model": row["folds_of"][v["metric"]],
                                  "baseline": row["folds_of"][f"baseline/{v['baseline']}/"
                                                              f"{v['metric'].removeprefix('test/')}"]}}
                    for v in found],
           "machine": machine(), "date": datetime.date.today().isoformat(), "commit": commit()}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(Path(path), json.dumps(rec, indent=1) + "\n")
    return rec
