"""`python -m surgformer.report MULTIRUN_DIR [--paper | --compare DIR ... [--folds BCD]]`; `--tables results`
renders the committed records into the docs (surgformer/report/records.py)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from surgformer.report import NoSweep, compare, paper_tables, write_report


def main(argv=None) -> int:
    """The command line. Kept whole: the argument list, then one branch per mode, each a call into report/."""
    p = argparse.ArgumentParser(prog="python -m surgformer.report", description="Combine the jobs of a sweep into "
                                "report.md / report.csv (folds averaged per configuration).")
    p.add_argument("sweep_dir", nargs="*", help="a multirun folder; with --paper, the folder holding the paper_* "
                                                "sweeps; with --compare, several")
    p.add_argument("--paper", action="store_true", help="write the paper's three tables (see make reproduce)")
    p.add_argument("--compare", action="store_true", help="print the sweeps' configurations side by side")
    p.add_argument("--folds", help="with --compare: only these folds (e.g. B or BCD)")
    p.add_argument("--vs", metavar="KEY", help="also tabulate and plot the headline metrics against this override "
                                               "(e.g. model.window_s), into versus_<KEY>.md/.png; with several "
                                               "folders, over all their jobs (a job not setting KEY: its config's); "
                                               "A+B: two overrides as one setting")
    p.add_argument("--metrics", help="with --vs: these metrics (comma-separated, e.g. test/fde,test/min_fde@5) "
                                      "instead of the headline, the first six plotted")
    p.add_argument("--tables", metavar="DIR", help="rewrite the marked tables of README.md and docs/ from the "
                                                  "records in DIR (results/)")
    p.add_argument("--check", action="store_true", help="with --tables: change nothing, exit 1 where a doc differs")
    p.add_argument("--record", metavar="FILE", help="add the sweep as a row of this record (results/NAME.json)")
    p.add_argument("--row", help="with --record: the row's id (a row of that id is replaced)")
    p.add_argument("--label", help="with --record: the row's label in the table")
    p.add_argument("--command", help="with --record: the command that made the sweep")
    p.add_argument("--rivals", action="store_true", help="with --record: the sweep's forecast metrics against "
                                                          "their best baselines, one row each (--label: its title)")
    a = p.parse_args(argv)
    shown = a.metrics.split(",") if a.metrics else None
    from surgformer.report import records

    try:
        if a.tables:
            changed = records.update(a.tables, check=a.check)
            for doc in changed:
                print(f"{'differs from its records' if a.check else 'rewritten'}: {doc}")
            return 1 if a.check and changed else 0
        if not a.sweep_dir:
            p.error("a multirun folder, or --tables DIR")
        if a.record and a.rivals:
            records.record_rivals(a.sweep_dir, a.record, a.label or Path(a.record).stem, a.command or "")
            print(f"recorded {', '.join(a.sweep_dir)} against its baselines in {a.record}")
            return 0
        if a.record:
            if not a.row or not a.label:
                p.error("--record needs --row ID and --label TEXT")
            records.record_sweep(a.sweep_dir, a.record, a.row, a.label, a.command)
            print(f"recorded {', '.join(a.sweep_dir)} as row {a.row} of {a.record}")
            return 0
        if a.compare:
            print(compare(a.sweep_dir, a.folds))
            return 0
        if len(a.sweep_dir) > 1 and not a.vs:
            p.error("several folders need --compare or --vs KEY")
        if len(a.sweep_dir) > 1:  # --vs over several sweeps (e.g. today's default beside data.pool=[...])
            from surgformer.report.versus import write_versus

            print(write_versus(a.sweep_dir, a.vs, shown).read_text())
            return 0
        if a.paper:
            path = paper_tables(a.sweep_dir[0])
            print(path.read_text())
            print(f"written: {path}")
            return 0
        md, csv_path = write_report(a.sweep_dir[0])
        if a.vs:
            from surgformer.report.versus import write_versus

            print(write_versus(a.sweep_dir[0], a.vs, shown).read_text())
    except (NoSweep, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(md.read_text())
    print(f"written: {md}, {csv_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
