"""Label new recordings with a trained recogniser:

    python -m surgformer.annotate --ckpt RUN_OR_CKPT_OR_SWEEP --input FILE_OR_DIR --out DIR

--ckpt takes a checkpoint, a run folder (the checkpoint it was tested with; a final model: +experiment=final)
or a sweep (its fold models' posteriors averaged). --input takes a 76-column JIGSAWS kinematics file, a CSV or
Parquet recording (data=table: read with the column map the model was trained with, or --table MAP.yaml), or a
folder of them (unlabelled recordings are the main use; where a transcription sits in the JIGSAWS layout beside
the file, or a label table beside a table recording, the scores against it are added). For every recording DIR
holds:
  <name>.txt             a transcription in JIGSAWS's format ("start end G<k>", 1-based 30 Hz frames, inclusive;
                         a table's counted from its first row: unusable first rows stay unlabelled frames)
  <name>.confidence.txt  the same segments with the mean posterior of the chosen gesture over each one
  <name>.posteriors.csv  per-frame posteriors (frame, and for a table its time on the recording's clock, then the
                         gestures the model learnt)
  <name>.png             the timeline (and the ground truth, where there is one)
  <name>.forecast.csv    with --pred (and --traj): at every frame the predictor samples, the estimated current
                         gesture, the next one it predicts within its horizon and in how many seconds (empty:
                         no change foreseen), and with --traj each tooltip's predicted position at the horizon
                         (mm); the predictors are fed the recogniser's labels, as in the cascade (with an online
                         recogniser every forecast reads only the frames up to its own)
and DIR/summary.csv, DIR/summary.md: per recording and gesture, segments, total and mean seconds and the share
of the recording (what skill-assessment work reads next). A bad file is reported with its file and line and
skipped; the rest are annotated. Exit code 0: every file annotated; 1: some were skipped; 2: a usage error.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from surgformer import plots, segmental
from surgformer.checkpoints import CheckpointError, finished_runs, load_module, trained_folder
from surgformer.config import run_cli
from surgformer.data.jigsaws import parse_transcription
from surgformer.data.schema import GESTURE_NAMES, DataError
from surgformer.data.table import SUFFIXES, labels_beside, read_any
from surgformer.data.table_map import UNITS, TableSpec, layout
from surgformer.files import atomic_write_text
from surgformer.stream import Pipeline, Streamer
from surgformer.tasks.recognition import UNSEEN

HZ = 30


def checkpoints(path: str | Path) -> list[Path]:
    """The checkpoints --ckpt names: a file, a run (the checkpoint it was tested with) or a sweep (every run)."""
    path = Path(path)
    if path.is_file():
        return [path]
    runs = [path] if (path / "metrics.json").is_file() else finished_runs(path)
    if not runs:
        raise CheckpointError(f"{path}: no checkpoint, run or sweep of runs")
    out = []
    for run in runs:
        folder = trained_folder(run)
        rec = json.loads((folder / "metrics.json").read_text())
        out.append(folder / "checkpoints" / f"{rec.get('tested_checkpoint', 'last')}.ckpt")
    return out


def recordings(path: str | Path, spec: TableSpec | None = None) -> list[Path]:
    """--input's recordings: the file, or a folder's kinematics files and tables (not their label tables)."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise DataError(f"--input {path}: no such file or folder")
    return sorted(p for p in path.iterdir() if p.suffix in (".txt", *SUFFIXES) and not p.name.startswith(".")
                  and not (spec and spec.labels and p.name.endswith(spec.labels)))


def transcription_of(kin: Path) -> Path | None:
    """<Task>/transcriptions/<name>.txt beside <Task>/kinematics/AllGestures/<name>.txt, if there is one."""
    cand = kin.parent.parent.parent / "transcriptions" / kin.name
    return cand if kin.parent.name == "AllGestures" and cand.is_file() else None


def transcription(labels: np.ndarray, probs: np.ndarray, lead: int = 0, names: list[str] | None = None
                  ) -> tuple[str, str]:
    """JIGSAWS transcription lines of the labelled segments (class 0, no gesture, is left out, as in the
    release), and the same lines with each segment's mean posterior of its gesture; frames counted from the
    recording's first row, `lead` unusable frames before the first labelled one; `names`: the dataset's label
    names by class (default G<k>)."""
    names = names or GESTURE_NAMES
    lines, conf = [], []
    for g, s, e in segmental.segments(labels):
        if g <= 0:
            continue
        lines.append(f"{s + 1 + lead} {e + lead} {names[g]}")
        conf.append(f"{s + 1 + lead} {e + lead} {names[g]} {float(np.nanmean(probs[s:e, g])):.3f}")
    return "\n".join(lines) + "\n", "\n".join(conf) + "\n"


def seen_gestures(modules) -> list[int]:
    """The gestures any of the recognisers learnt (their training users performed): the posteriors' columns."""
    seen = set()
    for m in modules:
        prior = getattr(m, "log_prior", None)
        seen |= set(range(m.n_classes)) if prior is None or not (prior > UNSEEN).any() else set(
            np.flatnonzero(prior.cpu().numpy() > UNSEEN).tolist())
    return sorted(seen)


def summary_rows(name: str, labels: np.ndarray, names: list[str] | None = None) -> list[dict]:
    names = names or GESTURE_NAMES
    n, runs = len(labels), segmental.segments(labels)
    rows = []
    for g in sorted(set(labels.tolist()) - {segmental.NONE}):
        segs = [(s, e) for gg, s, e in runs if gg == g]
        total = sum(e - s for s, e in segs) / HZ
        rows.append({"recording": name, "gesture": names[g], "segments": len(segs), "total_s": round(total, 2),
                     "mean_s": round(total / len(segs), 2), "share": round(total * HZ / n, 4)})
    return rows


def forecasts(labels: np.ndarray, kin: np.ndarray, pipe: Pipeline, names=GESTURE_NAMES) -> list[dict]:
    """Per frame the predictor samples: the current gesture (the recogniser's label), the first predicted gesture
    that differs from it and when (seconds), the gesture after the current one however far off and the seconds
    until the current one ends (a duration head: docs/streaming.md), and with a
    trajectory model the tooltips' positions at the horizon: the stream's pipeline, fed these labels instead of
    a streaming recogniser."""
    pipe.reset()
    rows = []
    for t, frame in enumerate(kin):
        out = pipe.step(frame, gesture=int(labels[t]) if labels[t] != segmental.NONE else None)
        p = out["prediction"]
        if p is None:
            continue
        row = {"frame": t + 1, "current": names[labels[t]],
               "next": "" if p["next_gesture"] is None else names[p["next_gesture"]],
               "change_in_s": "" if p["change_in_s"] is None else p["change_in_s"],
               "after": names[p["gesture_after"]] if "gesture_after" in p else "",
               "time_to_change_s": p.get("time_to_change_s", "")}
        if "trajectory" in out:
            end = out["trajectory"]["future_positions_mm"][-1] if out["trajectory"] else [""] * 6
            row |= {f"{side}_{a}_mm": v if v == "" else round(float(v), 2)
                    for (side, a), v in zip([(s, a) for s in ("left", "right") for a in "xyz"], end)}
        rows.append(row)
    return rows


def annotate(modules, path: Path, out: Path, max_bad_fraction: float,
             spec: TableSpec | None = None, pipe: Pipeline | None = None) -> tuple[list[dict], dict]:
    """One recording: its files in `out`, its summary rows and its scores against a transcription (if any)."""
    kin, issues, info = read_any(path, spec, max_bad_fraction)
    kin = kin.astype(np.float64)
    for i in issues:
        print(f"warning: {i}", file=sys.stderr)
    probs = np.mean([m.frame_posteriors(kin) for m in modules], 0)
    seen = seen_gestures(modules)
    unseen = np.setdiff1d(np.arange(probs.shape[1]), seen)
    if unseen.size:  # a gesture no training user performed is never named: the rest renormalised
        probs[:, unseen] = 0.0
        probs /= probs.sum(1, keepdims=True)
    known = ~np.isnan(probs).any(1)
    if not known.any():  # nothing written for it: a recording shorter than the model's window
        raise DataError(f"{path}: {len(kin)} usable frames, too short for the model (a window model labels a frame "
                        f"only from a whole window of {max(m.spec.obs * m.rate_step for m in modules)} frames)")
    labels = np.where(known, np.nan_to_num(probs).argmax(1), segmental.NONE)
    name = path.stem
    # a table's frames on the recording's own clock: its unusable first (last) rows kept as unlabelled frames
    first, last = info.get("span", (info.get("t0", 0.0), info.get("t0", 0.0) + (len(kin) - 1) / HZ))
    lead = int(round((info.get("t0", first) - first) * HZ))
    frames = range(-lead, max(len(kin), int(round((last - info.get("t0", first)) * HZ)) + 1))
    names = spec.names() if spec is not None else GESTURE_NAMES  # the dataset's label names (a table's map)
    text, conf = transcription(labels, probs, lead, names)
    atomic_write_text(out / f"{name}.txt", text)
    atomic_write_text(out / f"{name}.confidence.txt", conf)
    clock = [] if "t0" not in info else [f"time_{spec.time_unit}"]  # a table: where each frame is in the file
    with open(out / f"{name}.posteriors.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["frame", *clock, *(names[g] for g in seen)])
        for i in frames:
            t = [f"{(info['t0'] + i / HZ) / UNITS[spec.time_unit]:.6f}"] if clock else []
            p = probs[i, seen] if 0 <= i < len(probs) else np.full(len(seen), np.nan)
            w.writerow([i + 1 + lead, *t, *("" if np.isnan(v) else f"{v:.4f}" for v in p)])
    rows, scores, shown = summary_rows(name, labels, names), {}, {"estimate": labels}
    truth = transcription_of(path)
    found = labels_beside(path, spec, info, len(kin)) if truth is None else \
        parse_transcription(str(truth), truth.read_text(errors="replace"), len(kin))
    if found is not None:
        true = found[0]
        scores = segmental.trial_metrics(labels, true, 0 if spec is not None and spec.background is not None else None)
        shown["ground truth"] = true
    if pipe is not None:
        rows_f = [dict(r, frame=r["frame"] + lead) for r in forecasts(labels, kin, pipe, names)]
        with open(out / f"{name}.forecast.csv", "w", newline="") as f:
            w = csv.DictWriter(f, list(rows_f[0]) if rows_f else ["frame"])
            w.writeheader()
            w.writerows(rows_f)
    fig = plots.gesture_timeline(shown, HZ, f"{name}: {len(modules)} model(s)", names)
    fig.savefig(out / f"{name}.png", dpi=100)
    plt.close(fig)
    return rows, scores


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m surgformer.annotate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", required=True, help="a recognition checkpoint, run folder or sweep")
    p.add_argument("--input", required=True, help="a kinematics file or a folder of them")
    p.add_argument("--out", required=True)
    p.add_argument("--max-bad-fraction", type=float, default=0.05, help="as data.max_bad_fraction")
    p.add_argument("--table", help="CSV/Parquet recordings' column map (YAML of data.table; 'default': conf's); "
                                   "default: the one the model was trained with")
    p.add_argument("--pred", help="a gesture_pred checkpoint or run: forecasts of the next gesture and when")
    p.add_argument("--traj", help="a traj_pred checkpoint or run (needs --pred): the tooltips at the horizon")
    a = p.parse_args(argv)
    out = Path(a.out)
    if out.exists() and not out.is_dir():
        raise DataError(f"--out {out}: a file, not a folder (annotate writes a folder of transcriptions)")
    modules = [load_module(c, "gesture_recog") for c in checkpoints(a.ckpt)]
    spec = layout(a.table, modules)
    if a.traj and not a.pred:
        raise CheckpointError("--traj needs --pred: the trajectory model reads the predicted future gestures")
    # each model reads its own columns of the same frames (of the layout: 76 columns for JIGSAWS)
    pred, traj = (Streamer(load_module(checkpoints(c)[0], task), jit=False) if c else None
                  for c, task in ((a.pred, "gesture_pred"), (a.traj, "traj_pred")))
    pipe = Pipeline(None, pred, traj) if pred else None
    out.mkdir(parents=True, exist_ok=True)
    rows, scores, skipped = [], {}, []
    files = recordings(a.input, spec)
    for path in files:
        try:
            r, s = annotate(modules, path, out, a.max_bad_fraction, spec, pipe)
        except (DataError, OSError) as e:
            skipped.append(path)
            print(f"skipped: {e}", file=sys.stderr)
            continue
        rows += r
        if s:
            scores[path.stem] = s
    fields = ["recording", "gesture", "segments", "total_s", "mean_s", "share"]
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fields)
        w.writeheader()
        w.writerows(rows)
    md = ["| " + " | ".join(fields) + " |", "|" + "---|" * len(fields)]
    md += ["| " + " | ".join(str(r[k]) for k in fields) + " |" for r in rows]
    if scores:
        keys = list(next(iter(scores.values())))
        md += ["", "Against the transcriptions beside the recordings:", "", "| recording | " + " | ".join(keys) + " |",
               "|---|" + "---|" * len(keys)]
        md += [f"| {n} | " + " | ".join(f"{v:.3f}" for v in s.values()) + " |" for n, s in scores.items()]
    atomic_write_text(out / "summary.md", "\n".join(md) + "\n")
    done = len(files) - len(skipped)
    print(f"annotated {done} of {len(files)} recordings into {out}" + (f"; skipped {len(skipped)}: "
          + ", ".join(p.name for p in skipped) if skipped else ""))
    return 1 if skipped else 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
