"""`make bench`, streaming part: every streamed model's latency per output against its compute floor, an
ensemble's cost against one member's (streaming and a training epoch), and the exported ONNX step in
onnxruntime against the PyTorch stream; all in one run, one thread.

The floor of a model is its multiply-adds per output (as its exported forward computes them) at the machine's
single-thread matrix-product throughput measured in the same run: what the arithmetic alone would take. At batch 1
the products are small and a step is many of them, so the calls into PyTorch's operators cost more than their
arithmetic: the call floor is an output's operator calls (counted as it streams) at what the cheapest such call
costs on this machine (a small matrix product for a product, an in-place ReLU of 64 numbers for any other),
measured in a TorchScript loop in the same run: what the calls alone would take.
"""

from __future__ import annotations

import gc
import re
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import yaml
from torch.utils._python_dispatch import TorchDispatchMode

from surgformer.data.jigsaws import load_task
from surgformer.data.synthetic import ensure_synthetic
from surgformer.regimes import make_module

REPO = Path(__file__).resolve().parents[1]
PASSES = 3  # passes over the trial a streamed model's latencies are the median of
PRODUCTS = {"mm", "bmm", "addmm", "baddbmm", "matmul", "linear", "mv", "addmv"}  # the calls priced as products


def timed(fn, repeat: int = 1):
    """(the fastest of `repeat` calls' seconds, the last call's result); bench.py times with it too."""
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def mm_flops(n: int, calls: int = 1) -> float:
    """FLOP/s of an n x n float32 torch.mm at the current thread count (the fastest of 5 timings of `calls`)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    return calls * 2 * n**3 / timed(lambda: [torch.mm(a, b) for _ in range(calls)], 5)[0]


class Calls(TorchDispatchMode):
    """Counts the operator calls made while active, TorchScript's included: `all`, and `products` (matrix
    products)."""

    def __init__(self):
        super().__init__()
        self.all = self.products = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.all += 1
        self.products += func.__name__.split(".")[0] in PRODUCTS
        return func(*args, **(kwargs or {}))

    def floor_ms(self, costs: tuple[float, float]) -> float:
        """What these calls alone take at `costs` (call_costs: seconds a product, seconds any other call)."""
        return (self.products * costs[0] + (self.all - self.products) * costs[1]) * 1000


def _relus(x: torch.Tensor, n: int) -> torch.Tensor:
    for _ in range(n):
        x = x.relu_()
    return x


def _products(x: torch.Tensor, w: torch.Tensor, n: int) -> torch.Tensor:
    for _ in range(n):
        x = torch.baddbmm(x, x, w)
    return x


def call_costs(n: int = 20000) -> tuple[float, float]:
    """Seconds a call, one thread, in a TorchScript loop (the fastest of 5): a small matrix product ([1,64] by
    [64,64] plus [1,64], an online MS-TCN's 1x1 mix) and the cheapest call (an in-place ReLU of 64 numbers)."""
    x, w = torch.zeros(1, 1, 64), torch.zeros(1, 64, 64)
    with warnings.catch_warnings():  # torch.jit.script's deprecation notice: it is what runs the streamed steps
        warnings.simplefilter("ignore", DeprecationWarning)
        products, relus = torch.jit.script(_products), torch.jit.script(_relus)
    with torch.inference_mode():
        product = timed(lambda: products(x, w, n), 5)[0] / n
        cheap = timed(lambda: relus(x, n), 5)[0] / n
    return product, cheap


def calls_per_output(step, frames, start: int) -> Calls:
    """The operator calls of the first output step(i, frame) gives from frame `start` on."""
    for i in range(start, len(frames)):
        with Calls() as c:
            if step(i, frames[i]) is not None:
                return c
    raise ValueError("no output to count the calls of")


def _default(name: str) -> dict:
    return yaml.safe_load((REPO / "conf" / "model" / f"{name}.yaml").read_text())


def macs_per_output(module) -> float:
    """Multiply-adds of one streamed output as the exported forward computes it (a whole-trial model's per frame:
    its whole-trial forward over the export's frames, divided by them; LSTM cells, which the counter does not
    see, by their weights: one multiply-add per weight per step)."""
    from torch.utils.flop_counter import FlopCounterMode

    inputs = module.export_inputs(1)
    with FlopCounterMode(display=False) as fc, torch.no_grad():
        module.export_forward(*inputs)
    macs = fc.get_total_flops() / 2
    if module.REGIME == "trial":
        macs /= inputs[0].shape[1]
    lstm = sum(p.numel() for m in module.modules() if isinstance(m, torch.nn.LSTM)
               for n, p in m.named_parameters() if n.startswith("weight"))
    return macs + lstm * (1 if module.REGIME == "trial" else inputs[0].shape[1])


def online_modules() -> dict:
    """The whole-trial online models at their config defaults (conf/model/*.yaml), as 10 Hz recognisers; MS-TCN
    also as ensembles of 3 (a recogniser's and traj_pred's default) and as a 5-mode trajectory model that streams
    its covering paths."""
    out = {}
    for name in ("mstcn", "long_transformer", "trial_lstm"):
        cfg = _default(name)
        torch.manual_seed(0)
        out[f"gesture_recog, {name} (online, 10 Hz)"] = make_module("gesture_recog", model=cfg, hz=10, arm="psm").eval()
        if name == "mstcn":  # an ensemble: one stacked network, one call per layer for all members
            out["gesture_recog, mstcn x3 ensemble (online, 10 Hz)"] = make_module(
                "gesture_recog", model=cfg, hz=10, arm="psm", ensemble=3).eval()
            out["traj_pred, mstcn (10 Hz)"] = make_module(
                "traj_pred", model=cfg, hz=10, arm="psm", relative=True, damped=True).eval()
            out["traj_pred, mstcn x3 ensemble (the default, 10 Hz)"] = make_module(
                "traj_pred", model=cfg, hz=10, arm="psm", ensemble=3, relative=True, damped=True).eval()
            # 5 modes: the covering paths (hypotheses=cover, Lloyd's algorithm in numpy) are work done each frame
            out["traj_pred, mstcn, 5 modes, hypotheses=cover (10 Hz)"] = make_module(
                "traj_pred", model=cfg, hz=10, arm="psm", relative=True, damped=True, modes=5,
                hypotheses="cover").eval()
    return out


def _latencies(step, frames) -> np.ndarray:
    """ms per call of step(i, frame) that returns an output (None: no output on this frame)."""
    lat = []
    gc.collect()
    gc.disable()  # as a real-time loop would: no cyclic-GC pause inside a frame (refcounting still frees)
    try:
        for i, frame in enumerate(frames):
            t = time.perf_counter()
            if step(i, frame) is not None:
                lat.append((time.perf_counter() - t) * 1000)
    finally:
        gc.enable()
    return np.array(lat)


def _row(passes: list[np.ndarray], macs: float, flops: float, calls: Calls | None = None,
         costs: tuple[float, float] | None = None) -> dict:
    """One model's figures from PASSES passes over the trial: each latency the median of the passes' (a shared
    machine's pauses land in one pass, not in all)."""
    floor = 2 * macs / flops * 1000
    half = len(passes[0]) // 2
    p50, p99 = (float(np.median([np.percentile(lat, q) for lat in passes])) for q in (50, 99))
    late = np.median([np.median(lat[half:]) / np.median(lat[:half]) for lat in passes])
    row = {"outputs": len(passes[0]), "p50_ms": round(p50, 3), "p99_ms": round(p99, 3),
           "p50_late_over_early": round(float(late), 2),
           "macs_per_output": round(macs), "floor_ms": round(floor, 4), "p50_over_floor": round(p50 / floor, 1),
           "p99_over_floor": round(p99 / floor, 1)}
    if calls is not None:
        call_floor = calls.floor_ms(costs)
        row |= {"calls_per_output": calls.all, "products_per_output": calls.products,
                "call_floor_ms": round(call_floor, 3), "p50_over_call_floor": round(p50 / call_floor, 1)}
    return row


def onnx_step(module, trial):
    """A step(i, frame) that runs the exported streaming step in onnxruntime, fed as its contract says (None
    where onnxruntime is not installed)."""
    try:
        import onnxruntime as ort
    except ImportError:
        return None
    from surgformer.export import export_onnx

    with tempfile.TemporaryDirectory() as d:
        c = export_onnx(module, Path(d) / "step.onnx", step=True)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = opts.inter_op_num_threads = 1
        session = ort.InferenceSession(str(Path(d) / "step.onnx"), opts, providers=["CPUExecutionProvider"])
    names = [i["name"] for i in c["inputs"] if i["name"].startswith("state_")]
    state = {}

    def reset():  # from the trial's start again
        state.update(n=0, buffers=[np.zeros(i["shape"], np.float32) for i in c["inputs"] if i["name"] in names])

    def step(i, frame):
        if i % c["decimation"]:
            return None
        out = session.run(None, {"frame": frame[None].astype(np.float32), "n": np.array([state["n"]]),
                                 **dict(zip(names, state["buffers"]))})
        state["n"], state["buffers"] = state["n"] + 1, out[2:]
        return out[1]

    reset()
    step.reset = reset
    return step


def bench_streaming(cache: str, window_modules: dict, frames: int = 900) -> dict:
    """Per-output latency of Streamer.step at batch 1 on one thread, on the longest synthetic trial (a 10 Hz model
    gives an output every third frame): each task's window model (paper settings, `window_modules`), the
    whole-trial online models and the default recogniser's exported step in onnxruntime; each with its floor."""
    from surgformer.stream import Streamer

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    trial = max(load_task(ensure_synthetic(cache), "Suturing", cache_dir=cache).trials,
                key=lambda t: len(t.kinematics))  # the longest: the most frames to take percentiles over
    modules = window_modules | online_modules()
    out = {}
    try:
        flops = mm_flops(256, calls=20)  # one thread: the throughput a per-output floor is set against
        costs = call_costs()
        for label, module in modules.items():
            s = Streamer(module)

            def step(i, frame, s=s):  # frame i's true gesture and (trajectory) the next second's gestures
                fut = trial.labels[i + 3: i + 3 + 3 * s.spec.pred: 3]
                return s.step(frame, gesture=int(trial.labels[i]), future=fut if len(fut) == s.spec.pred else None)

            n = module.stream_frames(len(trial.kinematics), frames)
            _latencies(step, trial.kinematics[:60])  # warm-up: TorchScript optimises on early calls
            calls = calls_per_output(step, trial.kinematics, 60)
            passes = []
            for _ in range(PASSES):
                s.reset()
                s.frames = 0
                passes.append(_latencies(step, trial.kinematics[:n]))
            out[label] = _row(passes, macs_per_output(module), flops, calls, costs)
        default = modules["gesture_recog, mstcn (online, 10 Hz)"]
        ort_step = onnx_step(default, trial)
        if ort_step is not None:
            _latencies(ort_step, trial.kinematics[:60])
            passes = []
            for _ in range(PASSES):
                ort_step.reset()
                passes.append(_latencies(ort_step, trial.kinematics))
            out["gesture_recog, mstcn, exported step in onnxruntime"] = _row(passes, macs_per_output(default), flops)
    finally:
        torch.set_num_threads(threads)
    return {"models": out, "single_thread_mm_GFLOP_per_s": round(flops / 1e9, 1),
            "product_call_us": round(costs[0] * 1e6, 2), "cheapest_call_us": round(costs[1] * 1e6, 2)}


def bench_ensemble_training(cache: str, k: int = 3, epochs: int = 2) -> dict:
    """Seconds per training epoch (the faster of `epochs`, one thread, plain loop: loss, backward, Adam) of the
    default MS-TCN recogniser and of an ensemble of k, on the synthetic trials of fold B."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    out = {}
    try:
        for members in (1, k):
            torch.manual_seed(0)
            module = make_module("gesture_recog", model=_default("mstcn"), hz=10, arm="psm", ensemble=members)
            dm = module.make_datamodule({"name": "louo", "fold": "B", "val_frac": 0.0}, 0, root=str(
                ensure_synthetic(cache)), task="Suturing", arm="psm", hz=10, cache_dir=cache)
            dm.setup()
            opt = module.configure_optimizers()
            module.train()

            def epoch(module=module, dm=dm, opt=opt):
                for batch in dm.train_dataloader():
                    opt.zero_grad()
                    module.train_loss(batch).backward()
                    opt.step()

            out[members], _ = timed(epoch, epochs)
    finally:
        torch.set_num_threads(threads)
    return {"members": k, "one_model_epoch_s": round(out[1], 2), "ensemble_epoch_s": round(out[k], 2),
            "ratio": round(out[k] / out[1], 2)}


def streaming_tables(r: dict) -> list[str]:
    """The streaming figures as markdown: latency against the floor, then the ensembles against one member."""
    st = r["streaming"]
    m = st["models"]
    lines = [f"Streaming, batch 1, one thread, each latency the median of {PASSES} passes over the trial; floor = "
             "multiply-adds per output at the single-thread matrix-product rate measured in the same run "
             f"({st['single_thread_mm_GFLOP_per_s']} GFLOP/s); call floor = the operator calls of an output "
             "(matrix products among them) at the cheapest call's cost measured in the same run "
             f"({st.get('product_call_us')} µs a small product, {st.get('cheapest_call_us')} µs any other call); "
             "late / early: the median latency of the trial's second half over its first (about 1: the work per "
             "output does not grow with the trial):", "",
             "| model | outputs | multiply-adds per output | floor ms | calls (products) per output | call floor ms "
             "| p50 ms | p99 ms | p99 / floor | p50 / call floor | late / early |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for t, v in m.items():
        calls = f"{v['calls_per_output']} ({v['products_per_output']})" if "calls_per_output" in v else ""
        lines.append(f"| {t} | {v['outputs']} | {v['macs_per_output']:,} | {v['floor_ms']} | {calls} "
                     f"| {v.get('call_floor_ms', '')} | {v['p50_ms']} | {v['p99_ms']} | {v['p99_over_floor']} "
                     f"| {v.get('p50_over_call_floor', '')} | {v['p50_late_over_early']} |")
    pairs = [("gesture_recog, mstcn x3 ensemble (online, 10 Hz)", "gesture_recog, mstcn (online, 10 Hz)"),
             ("traj_pred, mstcn x3 ensemble (the default, 10 Hz)", "traj_pred, mstcn (10 Hz)"),
             ("gesture_recog, mstcn, exported step in onnxruntime", "gesture_recog, mstcn (online, 10 Hz)")]
    lines += ["", "| cost of | against | p50 ratio | p99 ratio |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {m[a]['p50_ms'] / m[b]['p50_ms']:.2f} | {m[a]['p99_ms'] / m[b]['p99_ms']:.2f} |"
              for a, b in pairs if a in m and b in m]
    if "ensemble_training" in r:
        e = r["ensemble_training"]
        lines += [f"| training epoch, MS-TCN recogniser x{e['members']} ({e['ensemble_epoch_s']} s) | one model "
                  f"({e['one_model_epoch_s']} s) | {e['ratio']} | |"]
    return lines


def summary_line(r: dict) -> str:
    """README's streaming sentence from a streaming record (bench/streaming.json)."""
    m, e = r["streaming"]["models"], r.get("ensemble_training")
    one, three = m["gesture_recog, mstcn (online, 10 Hz)"], m["gesture_recog, mstcn x3 ensemble (online, 10 Hz)"]
    onnx = m.get("gesture_recog, mstcn, exported step in onnxruntime")
    where = re.sub(r"\d+ threads, ", "", r["machine"])
    text = (f"Streaming ([bench/streaming.md](bench/streaming.md), {r['date']}, {where}, one thread): the online "
            f"MS-TCN recogniser p50 {one['p50_ms']} ms, p99 {one['p99_ms']} ms an output ({one['p99_over_floor']}x its "
            f"compute floor, {one.get('p50_over_call_floor', '?')}x its call floor at p50); an ensemble of 3 costs "
            f"{three['p50_ms'] / one['p50_ms']:.2f}x one model")
    if onnx:
        text += f", the exported ONNX step {onnx['p50_ms'] / one['p50_ms']:.2f}x the PyTorch step"
    if e:
        text += f"; training an ensemble of {e['members']}, {e['ratio']}x one model's epoch"
    return text + "."
