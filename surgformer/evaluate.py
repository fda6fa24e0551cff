"""Test finished runs again, with other test-time settings and the current metrics, without training:

    python -m surgformer.evaluate SWEEP_OR_RUN --out DIR [beam=4] [start=zeros]

Every run under SWEEP_OR_RUN (a folder with metrics.json and checkpoints/) is loaded from the checkpoint it was
tested with and tested on its own test split; the options (the task's TEST_TIME options: for recognition `beam`
and `start` = random | zeros) change only decoding. Each run writes DIR/<run name>[,options]/metrics.json (plus
trials.json and plots), so `DIR/report.md` aggregates the folds like any sweep and sits beside the original
sweep's report.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import lightning as L

from surgformer.checkpoints import load_run
from surgformer.models import ConfigError


def apply_options(module, options: dict[str, str]) -> None:
    for key, value in options.items():
        if key not in module.TEST_TIME:
            raise ConfigError(f"{key}={value}: only {sorted(module.TEST_TIME) or 'no options'} change at test time "
                              f"for {module.NAME}")
        module.set_test_option(key, value)


def run_test(module, dm) -> dict[str, float]:
    """The module's own test loop on dm's test split (its outputs stay in module.test_outputs())."""
    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, accelerator="cpu")
    trainer.test(module, datamodule=dm, verbose=False)
    return module.final_test_metrics


def evaluate_run(run: Path, out: Path, options: dict[str, str]) -> dict:
    from surgformer.run import analyse

    module, rec, dm = load_run(run)
    apply_options(module, options)
    metrics = {**run_test(module, dm), **module.baselines(dm)}
    out.mkdir(parents=True, exist_ok=True)
    extra, _ = analyse(module, dm, out)
    metrics.update(extra)
    record = {**{k: v for k, v in rec.items() if k not in ("metrics", "reused_from", "wall_time_s")},
              "metrics": metrics, "evaluated_from": str(run), "test_options": options}
    (out / "metrics.json").write_text(json.dumps(record, indent=2))
    # the report groups folds by their overrides: the original ones, plus the test-time options
    hydra = out / ".hydra"
    hydra.mkdir(exist_ok=True)
    overrides = run / ".hydra" / "overrides.yaml"
    items = overrides.read_text().splitlines() if overrides.is_file() else []
    items += [f"- test.{k}={v}" for k, v in options.items()]
    (hydra / "overrides.yaml").write_text("\n".join(items) + "\n")
    return record


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m surgformer.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", help="a run folder or a sweep of them")
    p.add_argument("--out", required=True)
    p.add_argument("options", nargs="*", help="key=value test-time options")
    a = p.parse_intermixed_args(argv)
    options = dict(o.split("=", 1) for o in a.options)
    runs = sorted(m.parent for m in Path(a.runs).glob("**/metrics.json")
                  if (m.parent / "checkpoints").is_dir() and "reused_from" not in json.loads(m.read_text()))
    if not runs:
        raise SystemExit(f"{a.runs}: no finished run (metrics.json beside checkpoints/)")
    suffix = "".join(f",test.{k}={v}" for k, v in options.items())
    for run in runs:
        rec = evaluate_run(run, Path(a.out) / f"{run.name}{suffix}", options)
        print(run.name, {k: round(v, 4) for k, v in rec["metrics"].items() if k.startswith("test/")
                         and "by_gesture" not in k})
    from surgformer.report import write_report

    md, _ = write_report(a.out)
    print(f"written {md}")


if __name__ == "__main__":
    main()
