"""Sweep reports: `python -m surgformer.report MULTIRUN_DIR`, and at the end of every multirun.

collect.py finds the jobs (done, failed, skipped, missing), aggregate.py combines folds (mean ± std per
configuration), render.py writes markdown / CSV / plots, paper_tables.py the paper's tables, callback.py the
Hydra callback, __main__.py the command line. Failed, skipped and missing jobs are listed, never averaged in."""

from __future__ import annotations

from surgformer.report.aggregate import aggregate
from surgformer.report.collect import Job, NoSweep, collect
from surgformer.report.paper_tables import paper_tables
from surgformer.report.write import compare, write_report

__all__ = ["Job", "NoSweep", "aggregate", "collect", "compare", "paper_tables", "write_report"]
