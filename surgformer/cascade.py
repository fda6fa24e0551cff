"""The cascade (the paper's future work), end to end: each stage fed the previous stage's estimates, never the
test ground truth, beside the same stages fed ground truth on the same windows.

    python -m surgformer.cascade --recog SWEEP --pred SWEEP [--traj SWEEP] --out DIR [beam=4 start=zeros]

SWEEP folders are LOUO multiruns (or single runs) of gesture_recog, gesture_pred and traj_pred on the same data
and arm, window or whole-trial models alike; folds are matched by cv.fold. Options after the folders set the
recogniser's test-time decoding (surgformer.evaluate); --pred-options switch_margin=M the
predictor's, --traj-options hypotheses=cover the trajectory model's. Per fold, on that fold's test trials:
  recognition  end-to-end accuracy (and teacher-forced, for the paper's autoregressive decoder);
  prediction   the current gestures are the recogniser's online labels (each frame from frames up to it:
               usable live), held to the predictor's rate, instead of the ground truth;
  forecasts    what comes next and when (change-window accuracy, next gesture, time to change, the chance of a
               change's ECE) fed ground truth and fed the recogniser's labels, each beside its baselines fed
               the same (holding the current gesture, the grammar, the survival baseline);
  trajectory   the current gestures are those labels and the future gestures the predictor's forecasts.
               A K-mode model (task.options.modes=K) also gives best-of-K, the true endpoint's NLL and the 50/90%
               coverage of its mixture, fed either way, beside the uncertain damped constant-velocity baselines.
Ground-truth-fed and estimate-fed figures are computed on the same windows (those whose every observed sample
has a recogniser estimate), each beside its trivial baseline: holding the true current gesture and holding
the recogniser's estimate; the tooltip staying put. Each fold writes DIR/cv.fold=<user>/metrics.json; DIR/report.md
aggregates them like any sweep and DIR/cascade.md puts one row per stage, ground-truth-fed beside estimate-fed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from surgformer import forecasts
from surgformer.calibrate import run_test
from surgformer.checkpoints import finished_runs, load_run
from surgformer.config import run_cli
from surgformer.errors import ConfigError
from surgformer.evaluate import apply_options, key_values
from surgformer.files import atomic_write_text
from surgformer.metrics import trajectory_errors
from surgformer.tasks.gestures import hold
from surgformer.tasks.trajectory import trivial_guesses, uncertain_baselines

TRAJ = ("fde", "ade", "mae_d")


def recognise(recog, dm) -> tuple[dict[int, np.ndarray], dict]:
    """Online labels per test trial at 30 Hz (NONE before the first estimate) and the recognition metrics, from
    the recogniser's own test loop."""
    m = run_test(recog, dm)
    online = {t: hold(v, recog.rate_step, len(dm.data.trials[t].labels)) for t, v in recog.online_labels(dm).items()}
    metrics = {"recog/end_to_end/acc": m["test/acc"]}
    if "test/acc_teacher_forced" in m:
        metrics["recog/teacher_forced/acc"] = m["test/acc_teacher_forced"]
    return online, metrics


def at_rate(labels30: dict[int, np.ndarray], module) -> dict[int, np.ndarray]:
    """30 Hz labels -> the samples a model at its own rate reads (every rate_step-th frame from the first)."""
    return {t: v[:: module.rate_step].astype(np.int64) for t, v in labels30.items()}


def _windows(forecast: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    return {t: np.flatnonzero((f >= 0).all(1)) for t, f in forecast.items()}


@torch.no_grad()
def cascade_fold(recog, pred, traj, dm_recog, dm_pred, dm_traj=None) -> tuple[dict, dict]:
    """Metrics of every stage, ground-truth-fed and estimate-fed, and the estimate-fed outputs."""
    online, metrics = recognise(recog, dm_recog)
    if dm_recog.seqs.names != dm_pred.seqs.names:
        raise ValueError("the recognition and prediction runs were tested on different trials")
    current = at_rate(online, pred)
    (est, *est_w), (gt, *gt_w) = pred.forecast_windows(dm_pred, current), pred.forecast_windows(dm_pred)
    rows = _windows(est)  # the windows every estimate exists for
    metrics.update(forecast_rows(pred, dm_pred, current, est_w, gt_w))
    hits = {"gt_fed": 0, "estimate_fed": 0, "baseline/hold_true": 0, "baseline/hold_estimate": 0}
    n, kept = 0, []
    P = pred.spec.pred
    for t, ends in rows.items():
        labels = dm_pred.seqs.labels[dm_pred.seqs.rows(t)]
        true = labels[ends[:, None] + 1 + np.arange(P)]
        hits["gt_fed"] += int((gt[t][ends] == true).sum())
        hits["estimate_fed"] += int((est[t][ends] == true).sum())
        hits["baseline/hold_true"] += int((labels[ends][:, None] == true).sum())
        hits["baseline/hold_estimate"] += int((current[t][ends][:, None] == true).sum())
        n += true.size
        kept.append(torch.from_numpy(est[t][ends]))
    metrics.update({f"pred/{k}/acc": v / max(n, 1) for k, v in hits.items()})
    metrics["pred/windows"], metrics["pred/horizon_s"] = n // P, P / pred.hz
    out = {"pred": torch.cat(kept) if kept else None, "traj": None}
    if traj is not None and dm_traj is not None:
        if traj.hz != pred.hz or traj.spec != pred.spec:
            raise ValueError("the trajectory and prediction runs must share the rate and window (data.hz, t_obs, "
                             "t_pred) for the forecasts to feed the trajectory model")
        # with K modes, the mixtures too (best-of-K, likelihood, coverage)
        (est_paths, est_mix), (gt_paths, gt_mix) = traj.paths(dm_traj, at_rate(online, traj), est), traj.paths(dm_traj)
        paths = {"gt_fed": [], "estimate_fed": [], "true": [], **{name: [] for name in BASELINES}}
        mixtures = {"gt_fed": [], "estimate_fed": []}
        for t, path in est_paths.items():
            ends = np.flatnonzero(~np.isnan(path).any((1, 2)))
            pos = dm_traj.seqs.pos[dm_traj.seqs.rows(t)]
            paths["estimate_fed"].append(path[ends])
            paths["gt_fed"].append(gt_paths[t][ends])
            for name, mix in (("gt_fed", gt_mix), ("estimate_fed", est_mix)):
                if t in mix:  # the rows of these windows (each mixture's t ascending, a superset of ends)
                    rows = np.searchsorted(mix[t][0], ends)
                    mixtures[name].append([m[rows] for m in mix[t][1]])
            paths["true"].append(pos[ends[:, None] + 1 + np.arange(traj.spec.pred)])
            guesses = trivial_guesses(torch.from_numpy(pos[ends]).double(), torch.from_numpy(pos[ends - 1]).double(),
                                      float(traj.damping), traj.spec.pred)
            for name in BASELINES:
                paths[name].append(guesses[name].numpy().astype(pos.dtype))
        p = {k: torch.from_numpy(np.concatenate(v)) if v else torch.zeros(0, traj.spec.pred, 6)
             for k, v in paths.items()}
        for name in ("gt_fed", "estimate_fed"):
            errs = trajectory_errors(p[name], p["true"], "") if len(p["true"]) else {}
            metrics.update({f"traj/{name}/{k}": errs.get(k, float("nan")) for k in (*TRAJ, "rmse_d")})
        for name in BASELINES:  # kinematics only: the same whatever the earlier stages fed
            base = trajectory_errors(p[name], p["true"], "") if len(p["true"]) else {}
            metrics.update({f"traj/baseline/{name}/{k}": base.get(k, float("nan")) for k in TRAJ})
        metrics["traj/windows"] = len(p["true"])
        if gt_mix and len(p["true"]):
            metrics.update(mixture_rows(traj, dm_traj, mixtures, p))
        out["traj"] = p["estimate_fed"].float()
    return metrics, out


def mixture_rows(traj, dm, mixtures: dict[str, list], p: dict[str, torch.Tensor]) -> dict[str, float]:
    """A K-mode trajectory model's own metrics (best-of-K, the true endpoint's NLL, 50/90% coverage) fed ground
    truth and fed estimates, beside the uncertain damped constant-velocity baselines on the same windows (fitted
    on the training users; kinematics only, so the same however the earlier stages were fed)."""
    true, K = p["true"].numpy(), traj.modes
    out = {}
    for name, parts in mixtures.items():
        modes, logw, sigma = (np.concatenate([m[i] for m in parts]) for i in range(3))
        ade, fde = forecasts.min_of_k(traj.best_of_k(modes, logw, sigma)[0], true)
        args = (true[:, -1], modes[:, :, -1], sigma, logw)
        out |= {f"traj/{name}/min_ade@{K}": float(ade.mean()), f"traj/{name}/min_fde@{K}": float(fde.mean()),
                f"traj/{name}/endpoint_nll": float(forecasts.endpoint_nll(*args).mean()),
                **{f"traj/{name}/coverage@{round(100 * lv)}": c for lv, c in forecasts.coverage(*args).items()}}
    guesses = {k: p[k].double() for k in BASELINES}
    base = uncertain_baselines(dm, float(traj.damping), K, (p["true"].double(), guesses))
    return out | {f"traj/{k}": v for k, v in base.items()}


def forecast_rows(pred, dm, current: dict[int, np.ndarray], est_w: list, gt_w: list) -> dict[str, float]:
    """What comes next and when (surgformer/forecasts.py) on the windows every estimate exists for, fed ground
    truth and fed the recogniser's labels, each beside its baselines fed the same: pred/<fed>/<metric> and
    pred/<fed>/baseline/<name>/<metric>."""
    keep = np.isin(gt_w[0], est_w[0])  # the same test loader in the same order: est's windows, a subset of gt's
    gt_w = [x[keep] for x in gt_w]
    labels = dm.seqs.labels.copy()  # the estimated labels in place of the truth, for what the model was fed
    for t, v in current.items():
        labels[dm.seqs.rows(t)] = v
    ends = dm.spec.last_observed(est_w[0])
    out = {}
    for fed, windows, view in (("gt_fed", gt_w, None), ("estimate_fed", est_w, pred.view(dm, labels, ends))):
        w = pred.test_windows(dm, windows[0])
        scores, _ = pred.forecast_scores(dm, w, *windows[1:], view=view)
        scores |= pred.baseline_forecasts(dm, w, view or (w["current"], w["elapsed"], w["pace"]))
        out.update({f"pred/{fed}/{k.removeprefix('test/')}": v for k, v in scores.items()})
    return out


BASELINES = ("constant_position", "damped_velocity")  # damping: the trajectory run's, fitted on its training users
HEADLINE = ["recog/end_to_end/acc", "recog/teacher_forced/acc", "pred/gt_fed/acc", "pred/baseline/hold_true/acc",
            "pred/estimate_fed/acc", "pred/baseline/hold_estimate/acc", "pred/gt_fed/change/acc",
            "pred/estimate_fed/change/acc", "pred/gt_fed/next/acc", "pred/estimate_fed/next/acc",
            "pred/estimate_fed/baseline/grammar/next/acc", "pred/gt_fed/time_to_change/mae_s",
            "pred/estimate_fed/time_to_change/mae_s", "pred/estimate_fed/baseline/survival/time_to_change/mae_s",
            "traj/gt_fed/fde", "traj/estimate_fed/fde",
            "traj/baseline/constant_position/fde", "traj/baseline/damped_velocity/fde", "traj/gt_fed/mae_d",
            "traj/estimate_fed/mae_d", "traj/baseline/constant_position/mae_d", "traj/baseline/damped_velocity/mae_d",
            "traj/gt_fed/ade", "traj/estimate_fed/ade", "traj/gt_fed/endpoint_nll", "traj/estimate_fed/endpoint_nll",
            "traj/baseline/damped_velocity_gaussian/endpoint_nll", "traj/gt_fed/coverage@90",
            "traj/estimate_fed/coverage@90", "traj/baseline/damped_velocity_gaussian/coverage@90", "pred/windows",
            "traj/windows"]


def stage_table(records: list[dict]) -> str:
    """One row per stage: ground-truth-fed beside estimate-fed (mean ± std over folds) and its baseline."""
    from surgformer.report.aggregate import mean_std

    def cell(key, pct=False):
        vals = [r["metrics"][key] for r in records if key in r["metrics"] and np.isfinite(r["metrics"][key])]
        if not vals:
            return ""
        m, s = mean_std(vals)
        if pct is None:  # a plain number (seconds, ECE)
            return f"{m:.2f} ± {s:.2f}"
        return f"{100 * m:.1f}% ± {100 * s:.1f}" if pct else f"{m:.2f} ± {s:.2f} mm"

    ahead = f"{records[0]['metrics'].get('pred/horizon_s', 1):g} s ahead" if records else ""
    lines = [f"Cascade, {len(records)} fold(s): {', '.join(sorted(str(r['fold']) for r in records))}", "",
             "| stage | fed ground truth | fed the previous stage's estimates | trivial baseline (fed truth / "
             "fed estimates) |", "|---|---|---|---|",
             f"| recognition, window accuracy (end to end) | | {cell('recog/end_to_end/acc', True)} | |",
             f"| prediction {ahead}, accuracy | {cell('pred/gt_fed/acc', True)} | "
             f"{cell('pred/estimate_fed/acc', True)} | hold the current gesture: "
             f"{cell('pred/baseline/hold_true/acc', True)} / {cell('pred/baseline/hold_estimate/acc', True)} |"]
    for key, what, base, pct in (
            ("change/acc", "accuracy on the windows where the gesture changes", "previous_gesture/change/acc", True),
            ("next/acc", "next gesture", "grammar/next/acc", True),
            ("time_to_change/mae_s", "time to change, MAE (s)", "survival/time_to_change/mae_s", None),
            ("change_prob/ece", "chance of a change, ECE", "survival/change_prob/ece", None)):
        name = {"previous_gesture": "hold the current gesture", "grammar": "grammar", "survival": "survival"}[
            base.split("/")[0]]
        lines.append(f"| prediction, {what} | {cell(f'pred/gt_fed/{key}', pct)} | "
                     f"{cell(f'pred/estimate_fed/{key}', pct)} | {name}: {cell(f'pred/gt_fed/baseline/{base}', pct)}"
                     f" / {cell(f'pred/estimate_fed/baseline/{base}', pct)} |")
    for k in TRAJ:
        lines.append(f"| trajectory {ahead}, {k.upper().replace('_', ' ')} | {cell(f'traj/gt_fed/{k}')} | "
                     f"{cell(f'traj/estimate_fed/{k}')} | constant position: "
                     f"{cell(f'traj/baseline/constant_position/{k}')}; damped constant velocity: "
                     f"{cell(f'traj/baseline/damped_velocity/{k}')} |")
    best = sorted({k.split("/")[-1] for r in records for k in r["metrics"] if k.startswith("traj/gt_fed/min_fde@")})
    if best:  # a K-mode trajectory model: its own metrics beside the uncertain baselines'
        k, gauss = best[0].split("@")[-1], ("damped_velocity_gaussian", "damped constant velocity + Gaussian")
        for key, what, (base, name) in (
                (best[0], "best of K, FDE (mm)", (f"damped_velocity_{k}", f"{k} scaled damped constant velocities")),
                ("endpoint_nll", "NLL of the true endpoint (nats)", gauss),
                ("coverage@50", "share of endpoints in the 50% region", gauss),
                ("coverage@90", "share of endpoints in the 90% region", gauss)):
            lines.append(f"| trajectory, {what} | {cell(f'traj/gt_fed/{key}', None)} | "
                         f"{cell(f'traj/estimate_fed/{key}', None)} | "
                         f"{name}: {cell(f'traj/baseline/{base}/{key}', None)} |")
    return "\n".join(lines) + "\n"


def paired_rows(records: list[dict]) -> list[str]:
    """Fed ground truth and fed estimates: each stage's metric against every baseline fed the same (and the
    trajectory baselines, kinematics only), fold by fold, as the report pairs a run with its baselines."""
    from surgformer.report.render import against_baselines

    lines = []
    for fed in ("gt_fed", "estimate_fed"):
        rename = {f"pred/{fed}/baseline/": "baseline/", f"pred/{fed}/": "test/", f"traj/{fed}/": "test/",
                  "traj/baseline/": "baseline/"}
        folds_of: dict[str, dict] = {}
        for r in records:
            for k, v in r["metrics"].items():
                prefix = next((p for p in rename if k.startswith(p)), None)
                if prefix is not None and np.isfinite(v):
                    folds_of.setdefault(rename[prefix] + k[len(prefix):], {})[r["fold"]] = v
        row = {"headline": [k for k in folds_of if k.startswith("test/")], "folds_of": folds_of,
               "n_folds": len(records)}
        lines += [f"**{fed.replace('_', ' ')}**", "", *against_baselines(row)]
    return lines


def _runs(folder: Path, task: str, where: str | None = None) -> dict[str, Path]:
    """fold -> run folder of the given task under a sweep (or the folder itself); `where` ("key=value,...")
    keeps the runs whose overrides include every one of them, for a sweep of several configurations."""
    from surgformer.report.collect import overrides

    want = dict(w.split("=", 1) for w in where.split(",")) if where else {}
    runs = {}
    for run in finished_runs(folder):  # a reused job is loaded from the job it reused
        rec = json.loads((run / "metrics.json").read_text())
        if rec.get("task") != task or rec.get("fold") is None:
            continue
        if any(overrides(run).get(k) != v for k, v in want.items()):
            continue
        fold = str(rec["fold"])
        if fold in runs:
            raise ConfigError(f"{folder} holds several {task} runs for fold {fold} ({runs[fold].name}, "
                             f"{run.name}): choose one configuration with --recog-where / --pred-where / "
                             "--traj-where key=value")
        runs[fold] = run
    if not runs:
        found = sorted({json.loads((r / "metrics.json").read_text()).get("task") for r in finished_runs(folder)})
        raise ConfigError(f"{folder}: no finished LOUO {task} run (metrics.json with a fold)"
                          + (f" with {where}" if where else "") + (f"; it holds {', '.join(map(str, found))} runs"
                                                                   if found else ""))
    return runs


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m surgformer.cascade", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--recog", required=True)
    p.add_argument("--pred", required=True)
    p.add_argument("--traj")
    p.add_argument("--out", required=True)
    p.add_argument("--recog-where", help="key=value[,...]: the recognition runs to use, in a sweep of several "
                                         "configurations (e.g. model.causal=True)")
    p.add_argument("--pred-where", help="the same for the prediction sweep")
    p.add_argument("--traj-where", help="the same for the trajectory sweep")
    p.add_argument("--pred-options", default="", help="key=value[,...]: the predictor's test-time options, e.g. "
                                                      "switch_margin=0.5 (default: the values each run chose on its "
                                                      "validation trials)")
    p.add_argument("--traj-options", default="", help="the same for the trajectory model, e.g. hypotheses=cover")
    p.add_argument("--record", metavar="FILE", help="also write the folds as a record (results/NAME.json)")
    p.add_argument("--command", default="", help="with --record: the commands that made the sweeps")
    p.add_argument("options", nargs="*", help="the recogniser's test-time decoding, e.g. beam=4 start=zeros")
    a = p.parse_intermixed_args(argv)
    options, pred_options = key_values(a.options), key_values(a.pred_options.split(","))
    traj_options = key_values(a.traj_options.split(","))
    stages = {"recog": _runs(a.recog, "gesture_recog", a.recog_where),
              "pred": _runs(a.pred, "gesture_pred", a.pred_where)}
    if a.traj:
        stages["traj"] = _runs(a.traj, "traj_pred", a.traj_where)
    folds = sorted(set.intersection(*(set(r) for r in stages.values())))
    if not folds:
        raise ConfigError("no fold is present in every stage's runs")
    from surgformer.report import write_report

    records = []
    for fold in folds:
        loaded = {k: load_run(v[fold]) for k, v in stages.items()}
        apply_options(loaded["recog"][0], options)
        apply_options(loaded["pred"][0], pred_options)
        traj = loaded.get("traj", (None, None, None))
        if traj[0] is not None:
            apply_options(traj[0], traj_options)
        metrics, _ = cascade_fold(loaded["recog"][0], loaded["pred"][0], traj[0],
                                  loaded["recog"][2], loaded["pred"][2], traj[2])
        rec = loaded["recog"][1]
        folder = Path(a.out) / f"cv.fold={fold}"
        folder.mkdir(parents=True, exist_ok=True)
        record = {"task": "cascade", "data_task": rec["data_task"], "data_root": rec["data_root"],
                  "arm": rec["arm"], "fold": fold, "metrics": metrics, "recognizer_options": options,
                  "predictor_options": pred_options, "trajectory_options": traj_options,
                  "headline": [k for k in HEADLINE if k in metrics], "direction": "maximize",
                  "runs": {k: str(v[fold]) for k, v in stages.items()}}
        atomic_write_text(folder / "metrics.json", json.dumps(record, indent=2))
        records.append(record)
        print(fold, json.dumps({k: round(v, 4) for k, v in metrics.items()}))
    md, _ = write_report(a.out)
    atomic_write_text(Path(a.out) / "cascade.md", stage_table(records) + "\n" + "\n".join(paired_rows(records)))
    print(stage_table(records))
    print(f"written {md} and {Path(a.out) / 'cascade.md'}")
    if a.record:
        from surgformer.report.records import record_cascade

        record_cascade(a.out, a.record, a.command)
        print(f"recorded in {a.record}")


if __name__ == "__main__":
    sys.exit(run_cli(main))
