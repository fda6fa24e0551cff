"""The cascade (the paper's future work): each stage fed the previous stage's estimates, not ground truth.

    python -m surgformer.cascade --recog SWEEP --pred SWEEP [--traj SWEEP] --out DIR

Options after the folders (beam=4 start=zeros) set the recogniser's test-time decoding (surgformer.evaluate).
SWEEP folders are LOUO multiruns (or single runs) of gesture_recog, gesture_pred and traj_pred on the same data
and arm; folds are matched by cv.fold. Per fold, on that fold's test trials:
  recognition  teacher-forced accuracy beside end-to-end (autoregressive) accuracy;
  prediction   the current gestures G[t+1..t+T_obs] are the recogniser's online labels (frame f labelled by
               the window ending at f: usable live) instead of the ground truth;
  trajectory   the encoder's gestures are the recogniser's labels and the decoder's future gestures the
               prediction model's estimates.
Ground-truth-fed and estimate-fed figures are computed on the same windows (those whose every input frame
has a recogniser estimate). Each fold writes DIR/cv.fold=<user>/metrics.json, and DIR/report.md aggregates them
like any sweep (`python -m surgformer.report DIR`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from surgformer import segmental
from surgformer.checkpoints import load_run
from surgformer.data.windows import rate_step
from surgformer.evaluate import apply_options, run_test
from surgformer.tasks import TrajectoryPrediction


def recognise(recog, dm) -> tuple[dict[int, np.ndarray], dict]:
    """Online labels per test trial (index -> labels at the recogniser's rate, NONE before the first window)
    and the recognition metrics, from the recogniser's own test loop."""
    m = run_test(recog, dm)
    o = recog.test_outputs()
    steps = np.arange(o["probs"].shape[1])
    online = {}
    for t in np.unique(o["trial"]):
        sel = o["trial"] == t
        length = int(dm.seqs.offsets[t + 1] - dm.seqs.offsets[t])
        online[int(t)] = segmental.frame_labels(o["t"][sel][:, None] + steps, o["probs"][sel], length)[0]
    metrics = {"recog/end_to_end/acc": m["test/acc"]}
    if "test/acc_teacher_forced" in m:
        metrics["recog/teacher_forced/acc"] = m["test/acc_teacher_forced"]
    return online, metrics


def _estimates(online: dict[int, np.ndarray], batch, every: int, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The recogniser's labels for each window's observed samples (at the 10 Hz model's rate) and a mask of
    the windows where all of them exist."""
    est = torch.stack([torch.from_numpy(online[int(tr)][(int(t) + np.arange(steps)) * every])
                       for tr, t in zip(batch["trial"], batch["t"])])
    return est.clamp(min=0), (est >= 0).all(1)


@torch.no_grad()
def cascade_fold(recog, pred, traj, dm_recog, dm_pred, dm_traj=None) -> tuple[dict, dict]:
    """Metrics of every stage, ground-truth-fed and estimate-fed, and the estimate-fed outputs."""
    online, metrics = recognise(recog, dm_recog)
    if dm_recog.seqs.names != dm_pred.seqs.names:
        raise ValueError("the recognition and prediction runs were tested on different trials")
    every = rate_step(pred.hparams.hz) // rate_step(recog.hparams.hz)
    out = {"pred": [], "traj": []}
    hits = {"gt_fed": 0, "estimate_fed": 0}
    n = 0
    for batch in dm_pred.test_dataloader():
        est, ok = _estimates(online, batch, every, pred.spec.obs)
        b = {k: v[ok] for k, v in batch.items()}
        if not len(b["k"]):
            continue
        for name, g in (("gt_fed", b["g_obs"]), ("estimate_fed", est[ok])):
            labels = pred.forward_batch(dict(b, g_obs=g)).argmax(-1)
            hits[name] += int((labels == b["g_fut"]).sum())
            if name == "estimate_fed":
                out["pred"].append(labels)
        n += b["g_fut"].numel()
    metrics.update({f"pred/{k}/acc": v / max(n, 1) for k, v in hits.items()})
    metrics["pred/windows"] = n // pred.spec.pred
    if traj is not None and dm_traj is not None:
        errs = {"gt_fed": [], "estimate_fed": []}
        for batch in dm_traj.test_dataloader():
            est, ok = _estimates(online, batch, every, traj.spec.obs)
            b = {k: v[ok] for k, v in batch.items()}
            if not len(b["k"]):
                continue
            g_fut = pred.forward_batch(dict(b, g_obs=est[ok])).argmax(-1)  # the prediction stage's estimate
            true = traj.to_mm(b["p_fut"][:, -1])
            for name, inputs in (("gt_fed", b), ("estimate_fed", dict(b, g_obs=est[ok], g_fut=g_fut))):
                p = traj.to_mm(traj.forward_batch(inputs)[:, -1])
                d = TrajectoryPrediction.with_distance
                errs[name].append((d(p) - d(true))[:, [3, 7]])
                if name == "estimate_fed":
                    out["traj"].append(p)
        for name, e in errs.items():
            e = torch.cat(e) if e else torch.zeros(0, 2)
            metrics[f"traj/{name}/mae_d"] = float(e.abs().mean())
            metrics[f"traj/{name}/rmse_d"] = float(e.pow(2).mean(0).sqrt().mean())
        metrics["traj/windows"] = sum(len(e) for e in errs["gt_fed"])
    return metrics, {k: torch.cat(v) if v else None for k, v in out.items()}


def _runs(folder: Path, task: str) -> dict[str, Path]:
    """fold -> run folder of the given task under a sweep (or the folder itself)."""
    runs = {}
    for m in sorted(Path(folder).glob("**/metrics.json")):
        rec = json.loads(m.read_text())
        if rec.get("task") == task and rec.get("fold") is not None and "reused_from" not in rec:
            runs[str(rec["fold"])] = m.parent
    if not runs:
        raise FileNotFoundError(f"{folder}: no finished LOUO {task} run (metrics.json with a fold)")
    return runs


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m surgformer.cascade", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--recog", required=True)
    p.add_argument("--pred", required=True)
    p.add_argument("--traj")
    p.add_argument("--out", required=True)
    p.add_argument("options", nargs="*", help="the recogniser's test-time decoding, e.g. beam=4 start=zeros")
    a = p.parse_intermixed_args(argv)
    options = dict(o.split("=", 1) for o in a.options)
    stages = {"recog": _runs(a.recog, "gesture_recog"), "pred": _runs(a.pred, "gesture_pred")}
    if a.traj:
        stages["traj"] = _runs(a.traj, "traj_pred")
    folds = sorted(set.intersection(*(set(r) for r in stages.values())))
    if not folds:
        raise SystemExit("no fold is present in every stage's runs")
    from surgformer.report import write_report

    for fold in folds:
        loaded = {k: load_run(v[fold]) for k, v in stages.items()}
        apply_options(loaded["recog"][0], options)
        traj = loaded.get("traj", (None, None, None))
        metrics, _ = cascade_fold(loaded["recog"][0], loaded["pred"][0], traj[0],
                                  loaded["recog"][2], loaded["pred"][2], traj[2])
        rec = loaded["recog"][1]
        folder = Path(a.out) / f"cv.fold={fold}"
        folder.mkdir(parents=True, exist_ok=True)
        record = {"task": "cascade", "data_task": rec["data_task"], "data_root": rec["data_root"],
                  "arm": rec["arm"], "fold": fold, "metrics": metrics, "recognizer_options": options,
                  "runs": {k: str(v[fold]) for k, v in stages.items()}}
        (folder / "metrics.json").write_text(json.dumps(record, indent=2))
        print(fold, json.dumps({k: round(v, 4) for k, v in metrics.items()}))
    md, _ = write_report(a.out)
    print(f"written {md}")


if __name__ == "__main__":
    main()
