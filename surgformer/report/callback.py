"""The Hydra callback that writes a sweep's report when the multirun ends."""

from __future__ import annotations

import json
from pathlib import Path

from hydra.experimental.callback import Callback

from surgformer.report.aggregate import aggregate
from surgformer.report.collect import expected_jobs
from surgformer.report.render import side_by_side

EXIT_FAILED_JOBS = 1


class ReportCallback(Callback):
    """Note the jobs a multirun asks for when it starts (so missing ones can be listed); write report.md /
    report.csv into the sweep folder when it ends, then exit 1 if a job failed, so a script or CI notices."""

    def on_multirun_start(self, config, **kwargs) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        sweep_dir.mkdir(parents=True, exist_ok=True)
        (sweep_dir / "expected_jobs.json").write_text(json.dumps(expected_jobs(config), indent=1))

    def on_multirun_end(self, config, **kwargs) -> None:
        from surgformer.report.collect import collect
        from surgformer.report.write import write_report

        sweep_dir = Path(config.hydra.sweep.dir)
        md, _ = write_report(sweep_dir)
        jobs = collect(sweep_dir)
        failed = [j.name for j in jobs if j.status == "failed"]
        if failed:
            print(f"surgformer: {len(failed)} job(s) failed (listed in the report): {', '.join(failed[:5])}")
        print("\n".join(side_by_side(aggregate(jobs))).rstrip())  # the headline table, then where the rest is
        print(f"surgformer: sweep report written to {md}")
        if failed:
            raise SystemExit(EXIT_FAILED_JOBS)
