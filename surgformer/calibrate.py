"""Each run chooses its own test-time options on its validation trials (the training users', never the test user):
after training, every option a task lists in `CALIBRATE` is tried over its values, one option after another in
the listed order, each scored on the validation windows by the metric it is listed with. The validation trials
are cut into stretches of BLOCK_S seconds; a value replaces the one set only where it beats it stretch by stretch
by more than the paired noise (the 95% interval of the mean difference excludes zero, surgformer.report.paired),
else the value set stays. `task.options.calibrate=false` keeps the values set. The chosen values go into
metrics.json (`calibration`), the console (one line) and every checkpoint of the run, so `surgformer.evaluate`,
the stream and annotate use them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import logging
import math

import lightning as L
import numpy as np
import torch

from surgformer.errors import ConfigError
from surgformer.report.paired import lower_is_better, paired

log = logging.getLogger("surgformer")
BLOCK_S = 10.0  # the validation trials in stretches of this many seconds: the units values are compared on


def tester() -> L.Trainer:
    return L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False,
                     enable_model_summary=False, accelerator="cpu")


def run_test(module, dm, split: str = "test", trainer: L.Trainer | None = None) -> dict[str, float]:
    """The module's own test loop on dm's test split (its outputs stay in module.test_outputs()); split="val":
    on the run's validation trials instead (choosing test-time options without looking at the test user).
    `trainer`: one to reuse (calibration's many loops), else a new one."""
    trainer = trainer or tester()
    if split == "val":
        if not len(dm.sets["val"]):
            raise ConfigError("this run has no validation trials (cv.val_frac=0)")
        trainer.test(module, dataloaders=dm.val_dataloader(), verbose=False)
    else:
        trainer.test(module, datamodule=dm, verbose=False)
    return module.final_test_metrics


def plan(module) -> list[tuple[str, tuple, str]]:
    """The (option, values, metric) of the module's CALIBRATE that its regime uses (a window model has no
    duration head to calibrate)."""
    out = []
    for key, values, metric in module.CALIBRATE:
        try:
            module.check_test_option(key, getattr(module.options, key))
        except ConfigError:
            continue
        out.append((key, values, metric))
    return out


def stretch_scores(module, dm, trainer: L.Trainer | None = None) -> dict[str, dict[int, float]]:
    """The validation windows' scores (module.tested_windows after a test loop on the validation trials), as the
    mean per stretch of BLOCK_S seconds of a trial: {metric: {stretch: mean}} (stretches a metric does not score,
    e.g. no change window in them, left out)."""
    run_test(module, dm, "val", trainer)
    scores, t = module.tested_windows(dm)
    trial = dm.seqs.trial_of(t)
    unit = trial * 10 ** 6 + (t - dm.seqs.offsets[trial]) // max(1, round(BLOCK_S * dm.hz))
    out = {}
    for metric, v in scores.items():
        ok = np.isfinite(v)
        ids, inv = np.unique(unit[ok], return_inverse=True)
        means = np.bincount(inv, v[ok], len(ids)) / np.bincount(inv, minlength=len(ids))
        out[metric] = dict(zip(ids.tolist(), means.tolist()))
    return out


@contextlib.contextmanager
def network_outputs_kept(net):
    """The network's outputs computed once per input while the test-time options are tried: those options act on
    what the network returns (decoding, priors, temperatures), never inside it, so every value tried after the
    first re-reads the validation trials' outputs instead of running the network on them again (inputs told
    apart by their bytes, not by identity: each loop builds its batches anew)."""
    forward, kept = net.forward, {}

    def key(v):
        if isinstance(v, torch.Tensor):
            return (tuple(v.shape), str(v.dtype), hashlib.blake2b(v.detach().contiguous().cpu().numpy().tobytes(),
                                                                  digest_size=16).digest())
        return repr(v)

    def kept_forward(*args, **kw):
        k = (tuple(map(key, args)), tuple((n, key(v)) for n, v in sorted(kw.items())))
        if k not in kept:
            kept[k] = forward(*args, **kw)
        return kept[k]

    net.forward = kept_forward
    try:
        yield
    finally:
        del net.forward  # the class's own forward again


def calibrate(module, dm, force: bool = False) -> dict:
    """Choose the module's calibrated test-time options on dm's validation trials and set them (module.options,
    module.calibrated); the record metrics.json keeps: per option its value, the value set before, the metric,
    each value's validation mean and the paired comparison of the chosen one (or of the best one, where it did
    not beat the value set). {} where the task calibrates nothing or `calibrate` is off (`force`: calibrate
    anyway, surgformer.evaluate --calibrate)."""
    steps = plan(module)
    if not steps or not (force or getattr(module.options, "calibrate", False)):
        return {}
    if not len(dm.sets["val"]):
        log.warning("calibration: this run has no validation trials (cv.val_frac=0): the test-time options stay "
                    "as set (%s)", ", ".join(f"{k}={getattr(module.options, k)}" for k, _, _ in steps))
        return {"skipped": "no validation trials"}
    start = module.options
    with network_outputs_kept(module.net):
        trainer = tester()
        record = {key: choose(module, dm, trainer, key, values, metric) for key, values, metric in steps}
    module.calibrated = {k: r["value"] for k, r in record.items()}
    module.outputs = {}
    on = f"{len(dm.trial_split.val)} validation trials" if dm.trial_split is not None else \
        f"{len(dm.split.val)} validation windows"  # cv=holdout: shuffled windows, not whole trials
    log.info("calibrated on %s (stretches of %g s): %s", on, BLOCK_S, "; ".join(describe(k, r) for k, r in
                                                                             record.items()))
    if module.options != start:
        log.debug("options before calibration: %s", start)
    return record


def choose(module, dm, trainer: L.Trainer, key: str, values: tuple, metric: str) -> dict:
    """One option tried over the value set and `values`, the others as calibrated so far: sets the chosen one
    (module.options) and returns its record."""
    set_before = getattr(module.options, key)
    means, units = {}, {}
    for v in dict.fromkeys((set_before, *values)):
        module.options = dataclasses.replace(module.options, **{key: v})
        units[v] = stretch_scores(module, dm, trainer)[metric]
        means[v] = float(np.mean(list(units[v].values()))) if units[v] else math.nan
    lower = lower_is_better(metric)
    best = min(means, key=lambda v: (means[v] if lower else -means[v]) if math.isfinite(means[v]) else math.inf)
    p = paired(units[set_before], units[best], lower)
    value = best if best != set_before and p["verdict"] == "better" else set_before
    module.options = dataclasses.replace(module.options, **{key: value})
    return {"value": value, "set": set_before, "metric": f"val/{metric}", "scores": {str(v): m for v, m in
            means.items()}, "compared": str(best), **{k: p[k] for k in ("mean", "lo", "hi", "verdict", "n")}}


def describe(key: str, r: dict) -> str:
    """One option's calibration in a few words: `switch_margin 0.8 -> 0.4 (val/acc +0.012 [+0.004, +0.020])`."""
    moved = f"{r['set']} -> {r['value']}" if r["value"] != r["set"] else f"{r['value']} kept"
    if r["compared"] == str(r["set"]):
        return f"{key} {moved} (no value better on {r['metric']})"
    if r["n"] < 2:
        return f"{key} {moved} ({r['metric']}: too few stretches to compare)"
    return f"{key} {moved} ({r['metric']} {r['compared']} vs {r['set']}: {r['mean']:+.4g} [{r['lo']:+.4g}, " \
           f"{r['hi']:+.4g}], {r['verdict']})"
