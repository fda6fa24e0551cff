"""Test finished runs again, with other test-time settings and the current metrics, without training:

    python -m surgformer.evaluate SWEEP_OR_RUN --out DIR [beam=4] [start=zeros] [filter=hmm] [--split val]
                                  [--calibrate]

Every run under SWEEP_OR_RUN (a folder with metrics.json and checkpoints/) is loaded from the checkpoint it was
tested with and tested on its own test split (`--split val`: on its validation trials, to choose an option
without looking at the test user); the options (the test-time fields of the task's options: for the
autoregressive recogniser `beam` and `start` = random | zeros, for whole-trial recognisers `filter` = none | hmm
and `filter_weight`)
change only decoding; a run is tested with the values it chose on its validation trials (surgformer/calibrate.py)
unless given others, and `--calibrate` chooses them again (from the values the run was configured with, those
given replacing them). An ensemble's members are scored alone too
(metrics.json `members`, on the split asked for). Each run writes DIR/<run name>[,options]/metrics.json (plus
trials.json and plots), so `DIR/report.md` aggregates the folds like any sweep and sits beside the original
sweep's report.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from surgformer.calibrate import calibrate, run_test
from surgformer.checkpoints import finished_runs, load_run, trained_folder
from surgformer.config import job_dir, run_cli
from surgformer.errors import ConfigError
from surgformer.files import atomic_write_text


def key_values(items) -> dict[str, str]:
    """key=value words -> {key: value}; a word without '=' is a ConfigError naming it."""
    bad = [o for o in items if o and "=" not in o]
    if bad:
        raise ConfigError(f"{bad[0]!r}: test-time options are key=value (e.g. beam=4)")
    return dict(o.split("=", 1) for o in items if o)


def apply_options(module, options: dict[str, str]) -> None:
    for key, value in options.items():
        module.set_test_option(key, value)


def on_split(metrics: dict, split: str) -> dict:
    """Test-loop metrics named for the split they were scored on (test/acc -> val/acc on the validation trials)."""
    return {k.replace("test/", f"{split}/", 1): v for k, v in metrics.items()}


def evaluate_run(run: Path, out: Path, options: dict[str, str], split: str = "test",
                 recalibrate: bool = False) -> dict:
    from surgformer.run import analyse, score_members

    module, rec, dm = load_run(run)
    if recalibrate:  # from the options it was trained with, those given set first: what calibration starts from
        module.use_calibrated({})
        apply_options(module, options)
        calibration = calibrate(module, dm, force=True)
    else:
        calibration = rec.get("calibration")
        apply_options(module, options)
    out.mkdir(parents=True, exist_ok=True)
    if split == "val":  # the validation trials' metrics and whole-trial scores, named val/
        metrics = {**run_test(module, dm, "val"), **analyse(module, dm, out)[0]}
        metrics = on_split(metrics, "val")
    else:
        metrics = {**run_test(module, dm), **module.baselines(dm)}
        metrics.update(analyse(module, dm, out)[0])
    record = {**{k: v for k, v in rec.items() if k not in ("metrics", "reused_from", "wall_time_s")},
              "metrics": metrics, "evaluated_from": str(run), "test_options": options, "evaluated_on": split,
              "calibration": calibration,
              # an ensemble's members alone, on the same split: one model against the ensemble, on validation too
              "members": score_members(module, lambda: on_split(run_test(module, dm, split), split))}
    if split == "val":
        record["headline"] = [m.replace("test/", "val/", 1) for m in rec.get("headline", []) if m.startswith("test/")]
        record["headline"].append("val/trial/segmental_mean")
        keys = [k for k in metrics if k.startswith("val/trial/")]  # one number to choose by: the whole-trial scores
        metrics["val/trial/segmental_mean"] = sum(metrics[k] for k in keys) / max(1, len(keys))
    atomic_write_text(out / "metrics.json", json.dumps(record, indent=2))
    # the run's config beside it, so a report reads its settings (e.g. --vs data.t_pred over several folders)
    config = trained_folder(run) / "config.yaml"
    if config.is_file():
        atomic_write_text(out / "config.yaml", config.read_text())
    # the report groups folds by their overrides: the original ones, plus the test-time options
    hydra = out / ".hydra"
    hydra.mkdir(exist_ok=True)
    overrides = run / ".hydra" / "overrides.yaml"
    items = overrides.read_text().splitlines() if overrides.is_file() else []
    items += [f"- test.{k}={v}" for k, v in options.items()]
    (hydra / "overrides.yaml").write_text("\n".join(items) + "\n")
    return record


def folder_name(run_name: str, options: dict) -> str:
    """<run name>,test.<key>=<value>...: the run's folder for these options, shortened as sweep job folders are
    (config.job_dir; the report reads the options from .hydra/overrides.yaml). A name that fits a file name (255)
    is kept whole, as evaluate always wrote it: a job's name is at most 200 characters, the options add the rest."""
    return job_dir(run_name + "".join(f",test.{k}={v}" for k, v in options.items()), limit=255)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m surgformer.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", help="a run folder or a sweep of them")
    p.add_argument("--out", required=True)
    p.add_argument("options", nargs="*", help="key=value test-time options")
    p.add_argument("--split", choices=("test", "val"), default="test",
                   help="val: score the runs' validation trials (training users), to choose options without the "
                        "test user")
    p.add_argument("--calibrate", action="store_true",
                   help="choose the test-time options again on each run's validation trials (surgformer/calibrate.py) "
                        "before the options given")
    a = p.parse_intermixed_args(argv)
    options = key_values(a.options)
    runs = finished_runs(a.runs)
    if not runs:
        raise ConfigError(f"{a.runs}: no finished run (metrics.json beside checkpoints/, or reused from one)")
    for run in runs:
        name = folder_name(run.name, options | ({"calibrated": "yes"} if a.calibrate else {}))
        rec = evaluate_run(run, Path(a.out) / name, options, a.split, a.calibrate)
        print(run.name, {k: round(v, 4) for k, v in rec["metrics"].items() if k.startswith(("test/", "val/"))
                         and "by_gesture" not in k})
    from surgformer.report import write_report

    md, _ = write_report(a.out)
    print(f"written {md}")


if __name__ == "__main__":
    sys.exit(run_cli(main))
