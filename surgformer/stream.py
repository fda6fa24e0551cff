"""Streaming inference: feed a trained model one 76-column 30 Hz kinematics frame at a time.

    s = Streamer.from_checkpoint("run/checkpoints/last.ckpt", task="gesture_recog", arm="psm")
    for frame in frames:               # 76 floats each, as in a JIGSAWS kinematics row
        out = s.step(frame)            # None while the first window fills (and between 10 Hz samples)

The streamer keeps the rolling window, the decimation to the model's rate and the training normalisation (all
carried by the checkpoint). Each frame normalises only the new row; recognition runs the parallel decoder in one
pass, or the paper's autoregressive one greedily with cached keys/values. `Pipeline` chains recognition ->
prediction -> trajectory so each stage is fed the previous stage's estimates (the paper's future work).
Checkpoints load with `torch.load(weights_only=True)`.

Replay a recorded trial: `python -m surgformer.stream --ckpt PATH --replay KINEMATICS_FILE [--realtime]`.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np
import torch

from surgformer.checkpoints import CheckpointError, load_module
from surgformer.data.jigsaws import ARMS, N_COLS, POSITION_COLS, parse_transcription
from surgformer.data.windows import rate_step
from surgformer.export import Exportable, trace
from surgformer.tasks import TASKS, TaskModule


class FrameError(ValueError):
    """A frame that is not 76 finite numbers."""


def check_frame(frame) -> np.ndarray:
    try:
        x = np.asarray(frame, dtype=np.float64).ravel()
    except (TypeError, ValueError) as e:
        raise FrameError(f"not numeric: {e}") from None
    if x.size != N_COLS:
        raise FrameError(f"expected {N_COLS} numbers, got {x.size}")
    if not np.isfinite(x).all():
        raise FrameError(f"non-finite value in column {int(np.flatnonzero(~np.isfinite(x))[0]) + 1}")
    return x


class Streamer:
    def __init__(self, module: TaskModule, start_seed: int = 0, jit: bool = True):
        self.m = module.eval()
        # TorchScript at batch 1: the same arithmetic without Python's per-op cost (recognition's 30 decoder steps)
        self.net = trace(module, batch=1, optimize=True) if jit else Exportable(module)
        self.task, self.arm, self.spec = module.NAME, module.hparams.arm, module.spec
        self.every = rate_step(module.hparams.hz)
        self.cols, self.pos_cols = ARMS[self.arm], POSITION_COLS[self.arm]
        n = self.spec.obs
        self.k, self.p, self.g = deque(maxlen=n), deque(maxlen=n), deque(maxlen=n)
        self.frames = 0
        if self.task == "gesture_recog":  # a fixed start vector, so a replay is reproducible
            self.start = module.start_vector(1, torch.Generator().manual_seed(start_seed))

    @classmethod
    def from_checkpoint(cls, path, task: str | None = None, arm: str | None = None, **kw) -> Streamer:
        return cls(load_module(path, task, arm), **kw)

    def reset(self) -> None:
        self.k.clear(), self.p.clear(), self.g.clear()

    @torch.inference_mode()
    def step(self, frame, gesture: int | None = None, future=None) -> dict | None:
        """One raw 30 Hz frame. gesture_pred and traj_pred need the current gesture of this frame (`gesture`);
        traj_pred also the T_pred future gestures (`future`). Returns None until a full window is in (and on
        frames between two samples of a 10 Hz model); a bad frame raises FrameError and changes nothing."""
        x = check_frame(frame)
        i = self.frames
        self.frames += 1
        if i % self.every:
            return None
        m = self.m
        if self.task != "gesture_recog" and gesture is None:
            self.reset()  # no current gesture (e.g. the recogniser is still warming up): start the window again
            return None
        x = torch.from_numpy(x).float()
        self.k.append((x[self.cols] - m.feat_mean) / m.feat_std)
        self.p.append((x[self.pos_cols] * 1000.0 - m.pos_mean) / m.pos_std)
        if self.task != "gesture_recog":
            self.g.append(int(gesture))
        if len(self.k) < self.spec.obs:
            return None
        k = torch.stack(tuple(self.k))[None]
        if self.task == "gesture_recog":
            probs = self.net(k, self.start)[0, -1].softmax(-1)
            return {"gesture": int(probs.argmax()), "probs": probs.numpy()}
        g = torch.tensor([list(self.g)])
        if self.task == "gesture_pred":
            logits = self.net(k, g)[0]
            return {"future_gestures": logits.argmax(-1).numpy(), "probs": logits.softmax(-1).numpy()}
        fut = torch.as_tensor(np.asarray(future, dtype=np.int64))[None]
        if fut.shape != (1, self.spec.pred):
            raise ValueError(f"traj_pred needs {self.spec.pred} future gestures, got {tuple(fut.shape[1:])}")
        return {"future_positions_mm": self.net(k, g, torch.stack(tuple(self.p))[None], fut)[0].numpy()}


class Pipeline:
    """Recognition -> prediction -> trajectory, each stage fed the previous stage's estimates (the cascade)."""

    def __init__(self, recognizer: Streamer, predictor: Streamer | None = None, trajectory: Streamer | None = None):
        if trajectory is not None and predictor is None:
            raise ValueError("a trajectory stage needs a prediction stage for its future gestures")
        self.stages = (recognizer, predictor, trajectory)

    def step(self, frame) -> dict:
        recog, pred, traj = self.stages
        out = {"recognition": recog.step(frame)}
        current = out["recognition"]["gesture"] if out["recognition"] else None
        if pred is not None:
            out["prediction"] = pred.step(frame, gesture=current)
        if traj is not None:
            future = out["prediction"]["future_gestures"] if out.get("prediction") else None
            out["trajectory"] = traj.step(frame, gesture=current if future is not None else None, future=future)
        return out


# ---------------------------------------------------------------- replay CLI

def _rows(lines: list[bytes]):
    for no, raw in enumerate(lines, start=1):
        if not raw.strip():
            continue
        try:
            yield no, check_frame([float(t) for t in raw.split()])
        except (ValueError, FrameError) as e:
            yield no, FrameError(str(e))


def replay(args) -> int:
    s = Streamer.from_checkpoint(args.ckpt, args.task, args.arm)
    lines = Path(args.replay).read_bytes().splitlines()
    labels = None
    if args.transcription:
        n = sum(1 for line in lines if line.strip())
        labels, issues = parse_transcription(args.transcription, Path(args.transcription).read_text(), n)
        for i in issues:
            print(f"warning: {i}", file=sys.stderr)
    recog = Streamer.from_checkpoint(args.recognizer, "gesture_recog", s.arm) if args.recognizer else None
    pred = Streamer.from_checkpoint(args.predictor, "gesture_pred", s.arm) if args.predictor else None
    if s.task != "gesture_recog" and labels is None and recog is None:
        raise CheckpointError(f"{s.task} needs current gestures: pass --transcription or --recognizer")
    if s.task == "traj_pred" and pred is None and labels is None:
        raise CheckpointError("traj_pred needs future gestures: pass --predictor or --transcription")
    writer = csv.writer(open(args.out, "w", newline="")) if args.out else None
    if writer:
        writer.writerow(["line", "frame", "output", "latency_ms"])
    latencies, bad, frame_no, t0 = [], 0, 0, time.perf_counter()
    for line, x in _rows(lines):
        if isinstance(x, FrameError):
            bad += 1
            print(f"{args.replay}:{line}: bad frame skipped: {x}", file=sys.stderr)
            continue
        if args.realtime:
            time.sleep(max(0.0, t0 + frame_no / 30.0 - time.perf_counter()))
        t = time.perf_counter()
        current = future = None
        if recog is not None:
            r = recog.step(x)
            current = r["gesture"] if r else None
        elif labels is not None and frame_no < len(labels):
            current = int(labels[frame_no])
        if s.task == "traj_pred":
            if pred is not None:
                p = pred.step(x, gesture=current)
                future = p["future_gestures"] if p else None
            elif labels is not None:
                idx = frame_no + s.every * np.arange(1, s.spec.pred + 1)
                future = labels[np.minimum(idx, len(labels) - 1)]
            if future is None:
                current = None
        out = s.step(x, gesture=current, future=future)
        ms = (time.perf_counter() - t) * 1000
        frame_no += 1
        if out is None:
            continue
        latencies.append(ms)
        text = _describe(s.task, out)
        if writer:
            writer.writerow([line, frame_no - 1, text, f"{ms:.3f}"])
        elif not args.quiet:
            print(f"frame {frame_no - 1}: {text} ({ms:.2f} ms)")
    lat = np.array(latencies) if latencies else np.array([math.nan])
    print(f"{frame_no} frames, {len(latencies)} outputs, {bad} bad frames skipped; latency per output "
          f"p50 {np.percentile(lat, 50):.3f} ms, p99 {np.percentile(lat, 99):.3f} ms")
    return 0


def _describe(task: str, out: dict) -> str:
    if task == "gesture_recog":
        return f"G{out['gesture']} p={out['probs'].max():.2f}"
    if task == "gesture_pred":
        return "next: " + " ".join(f"G{g}" for g in out["future_gestures"])
    last = out["future_positions_mm"][-1]
    return "in 1 s (mm): " + " ".join(f"{v:.1f}" for v in last)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m surgformer.stream", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", required=True, help="checkpoint of the model to stream")
    p.add_argument("--replay", required=True, help="a 76-column kinematics file, replayed frame by frame")
    p.add_argument("--task", choices=sorted(TASKS), help="refuse a checkpoint of another task")
    p.add_argument("--arm", choices=sorted(ARMS), help="refuse a checkpoint of another arm")
    p.add_argument("--transcription", help="ground-truth gestures for the prediction tasks' decoder inputs")
    p.add_argument("--recognizer", help="gesture_recog checkpoint whose estimates feed a prediction model")
    p.add_argument("--predictor", help="gesture_pred checkpoint whose estimates feed a trajectory model")
    p.add_argument("--realtime", action="store_true", help="pace the replay at 30 frames per second")
    p.add_argument("--out", help="write per-frame output and latency to this CSV instead of printing")
    p.add_argument("--quiet", action="store_true", help="print the summary only")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    try:
        return replay(a)
    except (CheckpointError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
