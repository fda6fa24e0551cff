"""Streaming inference: feed a trained model one 30 Hz kinematics frame at a time (76 columns
for JIGSAWS; a table's layout: 19 a body, 1 a channel).

    s = Streamer.from_checkpoint("run/checkpoints/last.ckpt", task="gesture_recog", arm="psm")
    for frame in frames:               # 76 floats each, as in a JIGSAWS kinematics row (s.width)
        out = s.step(frame)            # None while a window fills (and between two samples of a 10 Hz model)

The streamer keeps the file's clock, the decimation to the model's rate and the training normalisation (all carried
by the checkpoint). Each regime (surgformer/regimes/) gives the adapter: a window model keeps the rolling window
and runs a TorchScript trace of itself at batch 1 (recognition: the parallel decoder in one pass, or the paper's
autoregressive one greedily with cached keys/values); a whole-trial online model keeps its state (convolution
rings, attention keys/values, LSTM state), so every frame costs the same however long the trial. `Pipeline` chains
recognition -> prediction -> trajectory so each stage is fed the previous stage's estimates (the paper's future
work).
Checkpoints load with `torch.load(weights_only=True)`.

Replay a recorded trial: `python -m surgformer.stream --ckpt PATH --replay KINEMATICS_FILE [--realtime]`.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from surgformer.checkpoints import CheckpointError, load_module
from surgformer.config import run_cli
from surgformer.data.jigsaws import parse_transcription
from surgformer.data.schema import FLOAT32_MAX, N_COLS, DataError
from surgformer.data.table import SUFFIXES, read_any
from surgformer.data.table_map import layout
from surgformer.forecasts import next_change
from surgformer.regimes import TASKS
from surgformer.tasks import TaskModule


class FrameError(ValueError):
    """A frame that is not the layout's number of finite numbers (76 for JIGSAWS) within float32's range."""


def check_frame(frame, width: int = N_COLS) -> np.ndarray:
    try:
        x = np.asarray(frame, dtype=np.float64).ravel()
    except (TypeError, ValueError) as e:
        raise FrameError(f"not numeric: {e}") from None
    if x.size != width:
        raise FrameError(f"expected {width} numbers, got {x.size}")
    if not np.isfinite(x).all():
        raise FrameError(f"non-finite value in column {int(np.flatnonzero(~np.isfinite(x))[0]) + 1}")
    if (np.abs(x) > FLOAT32_MAX).any():
        raise FrameError(f"value out of float32 range in column {int(np.flatnonzero(np.abs(x) > FLOAT32_MAX)[0]) + 1}")
    return x


class Streamer:
    def __init__(self, module: TaskModule, start_seed: int = 0, jit: bool = True):
        self.m = module.eval()
        self.task, self.arm, self.spec = module.NAME, module.hparams.arm, module.spec
        self.every, self.needs, self.width = module.rate_step, module.STREAM_INPUTS, module.inputs.layout.width
        self.adapter = module.stream_adapter(jit=jit, start_seed=start_seed)
        self.frames, self.last_good = 0, None

    @classmethod
    def from_checkpoint(cls, path, task: str | None = None, arm: str | None = None, **kw) -> Streamer:
        return cls(load_module(path, task, arm), **kw)

    def reset(self) -> None:
        self.adapter.reset()

    @property
    def start(self) -> torch.Tensor | None:
        """The autoregressive recogniser's fixed start vector (None for other models)."""
        return getattr(self.adapter, "context", {}).get("start")

    @torch.inference_mode()
    def step(self, frame, gesture: int | None = None, future=None) -> dict | None:
        """One raw 30 Hz frame. A prediction model needs the current gesture of this frame (`gesture`), a
        trajectory model also the T_pred future gestures (`future`). Returns None until a window is full (and
        on frames between two samples of a 10 Hz model). A bad frame raises FrameError and changes nothing:
        call gap() for it to keep the stream's clock."""
        return self._advance(check_frame(frame, self.width), gesture, future)

    @torch.inference_mode()
    def gap(self, gesture: int | None = None, future=None) -> None:
        """A frame that was lost (unreadable): the clock moves on, so frame numbers and the decimation stay the
        file's; where the model takes a sample at this frame, the last good frame stands in for it."""
        if self.last_good is None:
            self.frames += 1
            return
        self._advance(self.last_good, gesture, future)

    def _advance(self, x: np.ndarray, gesture, future):
        i = self.frames
        self.frames += 1
        self.last_good = x
        if i % self.every:
            return None
        if ("gesture" in self.needs and gesture is None) or ("future" in self.needs and future is None):
            self.reset()  # no current gesture (e.g. the recogniser is still warming up): start the window again
            return None
        k, p = self.m.normalise_frame(torch.from_numpy(x).float())
        return self.adapter.step(k, p, gesture, future)


class Pipeline:
    """Recognition -> prediction -> trajectory, each stage fed the previous stage's estimates (the cascade). With
    no recogniser (None), step() is given each frame's current gesture (e.g. labels made offline: annotate)."""

    def __init__(self, recognizer: Streamer | None, predictor: Streamer | None = None,
                 trajectory: Streamer | None = None):
        if trajectory is not None and predictor is None:
            raise ValueError("a trajectory stage needs a prediction stage for its future gestures")
        self.stages = (recognizer, predictor, trajectory)

    def reset(self) -> None:
        for s in self.stages:
            if s is not None:
                s.reset()

    def step(self, frame, gesture: int | None = None) -> dict:
        recog, pred, traj = self.stages
        out = {"recognition": recog.step(frame)} if recog is not None else {}
        current = out["recognition"]["gesture"] if out.get("recognition") else gesture
        if pred is not None:
            out["prediction"] = pred.step(frame, gesture=current)
            if out["prediction"]:  # what a user acts on: the next gesture and when
                nxt, when = next_change(out["prediction"]["future_gestures"], current, pred.every / 30)
                out["prediction"] |= {"next_gesture": nxt, "change_in_s": when}
        if traj is not None:
            future = out["prediction"]["future_gestures"] if out.get("prediction") else None
            out["trajectory"] = traj.step(frame, gesture=current if future is not None else None, future=future)
        return out


# ---------------------------------------------------------------- replay CLI

SHOWN = 5  # problems printed one by one before the rest are counted

def _rows(lines: list[bytes]):
    """(line number, frame or FrameError) for every row: each line is a frame, as in the reader."""
    for no, raw in enumerate(lines, start=1):
        try:
            yield no, check_frame([float(t) for t in raw.split()])
        except (ValueError, FrameError) as e:
            yield no, FrameError(str(e))


def _table_rows(args, s):
    """A CSV/Parquet recording's frames, resampled to 30 Hz (frame k is 'line' k + 1 of the replay)."""
    kin, issues, _ = read_any(Path(args.replay), layout(args.table, [s.m]))
    for i in issues[:SHOWN]:
        print(f"warning: {i}", file=sys.stderr)
    return [(k + 1, row) for k, row in enumerate(kin.astype(np.float64))]


def replay(args) -> int:
    s = Streamer.from_checkpoint(args.ckpt, args.task, args.arm)
    if Path(args.replay).suffix in SUFFIXES:
        lines = _table_rows(args, s)
    else:
        lines = Path(args.replay).read_bytes().splitlines()
        while lines and not lines[-1].strip():
            lines.pop()  # trailing blank lines are not rows
        lines = list(_rows(lines))
    if not lines:
        raise DataError(f"{args.replay}: no usable frame (0 rows, 0 bad)")
    labels = None
    for flag, need in (("recognizer", "gesture"), ("predictor", "future")):
        if getattr(args, flag) and need not in s.needs:
            raise CheckpointError(f"--{flag}: {s.task} reads kinematics only; it takes no {need} estimates")
    if args.transcription:
        labels, issues = parse_transcription(args.transcription,
                                             Path(args.transcription).read_text(errors="replace"), len(lines))
        for i in issues[:SHOWN]:
            print(f"warning: {i}", file=sys.stderr)
        if len(issues) > SHOWN:
            print(f"warning: ... and {len(issues) - SHOWN} more problems in {args.transcription}", file=sys.stderr)
        if not labels.any():
            raise DataError(f"{args.transcription}: no usable transcription line (expected 'start end G<k>')")
    recog = Streamer.from_checkpoint(args.recognizer, "gesture_recog", s.arm) if args.recognizer else None
    pred = Streamer.from_checkpoint(args.predictor, "gesture_pred", s.arm) if args.predictor else None
    if "gesture" in s.needs and labels is None and recog is None:
        raise CheckpointError(f"{s.task} needs current gestures: pass --transcription or --recognizer")
    if "future" in s.needs and pred is None and labels is None:
        raise CheckpointError(f"{s.task} needs future gestures: pass --predictor or --transcription")
    out_file = open(args.out, "w", newline="") if args.out else None
    try:
        return _replay(args, s, lines, labels, recog, pred, out_file)
    finally:
        if out_file:
            out_file.close()


def _replay(args, s, lines, labels, recog, pred, out_file) -> int:
    writer = csv.writer(out_file) if out_file else None
    if writer:
        writer.writerow(["line", "frame", "output", "latency_ms"])
    latencies, bad, t0 = [], 0, time.perf_counter()
    for frame_no, (line, x) in enumerate(lines):  # (line, frame or FrameError); the file's clock: frame = line - 1
        if args.realtime:
            time.sleep(max(0.0, t0 + frame_no / 30.0 - time.perf_counter()))
        t = time.perf_counter()
        current = future = None
        ok = not isinstance(x, FrameError)
        if recog is not None:
            r = recog.step(x) if ok else recog.gap()
            current = r["gesture"] if r else None
        elif labels is not None and frame_no < len(labels):
            current = int(labels[frame_no])
        if "future" in s.needs:
            if pred is not None:
                p = pred.step(x, gesture=current) if ok else pred.gap(gesture=current)
                future = p["future_gestures"] if p else None
            elif labels is not None:
                idx = frame_no + s.every * np.arange(1, s.spec.pred + 1)
                future = labels[np.minimum(idx, len(labels) - 1)]
        if not ok:
            bad += 1
            if bad <= SHOWN:  # the first few, then one count (as the reader summarises)
                print(f"{args.replay}:{line}: bad frame skipped: {x}", file=sys.stderr)
            s.gap(gesture=current, future=future)
            continue
        out = s.step(x, gesture=current, future=future)
        ms = (time.perf_counter() - t) * 1000
        if out is None:
            continue
        latencies.append(ms)
        text = s.m.describe(out)
        if writer:
            writer.writerow([line, frame_no, text, f"{ms:.3f}"])
        elif not args.quiet:
            print(f"frame {frame_no}: {text} ({ms:.2f} ms)")
    n = len(lines)
    if bad > SHOWN:
        print(f"{args.replay}: ... and {bad - SHOWN} more bad frames skipped", file=sys.stderr)
    lat = np.array(latencies) if latencies else np.array([math.nan])
    print(f"{n} frames, {len(latencies)} outputs, {bad} bad frames skipped; latency per output "
          f"p50 {np.percentile(lat, 50):.3f} ms, p99 {np.percentile(lat, 99):.3f} ms")
    if bad == n:  # a data error, as the readers' (exit 2); an empty file was refused before the replay
        raise DataError(f"{args.replay}: no usable frame ({n} rows, {bad} bad)")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m surgformer.stream", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", required=True, help="checkpoint of the model to stream")
    p.add_argument("--replay", required=True, help="a 76-column kinematics file, or a CSV/Parquet recording "
                                                   "(data=table), replayed frame by frame")
    p.add_argument("--table", help="a CSV/Parquet recording's column map (YAML of data.table; 'default': "
                                   "conf's); default: the one the model was trained with")
    p.add_argument("--task", choices=sorted(TASKS), help="refuse a checkpoint of another task")
    p.add_argument("--arm", choices=("mtm", "psm"), help="refuse a checkpoint of another arm")
    p.add_argument("--transcription", help="ground-truth gestures for the prediction tasks' inputs")
    p.add_argument("--recognizer", help="gesture_recog checkpoint whose estimates feed a prediction model")
    p.add_argument("--predictor", help="gesture_pred checkpoint whose estimates feed a trajectory model")
    p.add_argument("--realtime", action="store_true", help="pace the replay at 30 frames per second")
    p.add_argument("--out", help="write per-frame output and latency to this CSV instead of printing")
    p.add_argument("--quiet", action="store_true", help="print the summary only")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    return replay(a)


if __name__ == "__main__":
    sys.exit(run_cli(main))
