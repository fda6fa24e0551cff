"""Writing a sweep's report (report.md, report.csv, plots) and side-by-side tables of several sweeps."""

from __future__ import annotations

from pathlib import Path

from surgformer.files import atomic_write_text
from surgformer.report.aggregate import aggregate
from surgformer.report.collect import collect
from surgformer.report.render import markdown, plot_by_gesture, side_by_side, write_csv


def write_report(sweep_dir: str | Path) -> tuple[Path, Path]:
    """report.md, report.csv (and per-gesture plots) in the sweep folder; NoSweep if it holds no sweep
    (then nothing is written)."""
    sweep_dir = Path(sweep_dir)
    jobs = collect(sweep_dir)
    rows = aggregate(jobs)
    md, csv_path = sweep_dir / "report.md", sweep_dir / "report.csv"
    atomic_write_text(md, markdown(sweep_dir, jobs, rows))
    plot_by_gesture(sweep_dir, rows)
    write_csv(csv_path, jobs, rows)
    return md, csv_path


def compare(sweep_dirs: list[str | Path], folds: str | None = None) -> str:
    """Side-by-side tables of several sweeps (e.g. decoders and baselines run separately): one line per
    configuration, named by its sweep folder (and its overrides when the folder holds several); `folds`
    (e.g. "B" or "BCD") keeps only those folds, so sweeps of different extent compare on the same users."""
    rows = []
    for d in sweep_dirs:
        jobs = [j for j in collect(d) if folds is None or str(j.record.get("fold")) in folds]
        agg = aggregate(jobs)
        name = Path(d).name
        rows += [dict(r, label=name if len(agg) == 1 else f"{name}: {r['config']}") for r in agg]
    return "\n".join(side_by_side(rows))
