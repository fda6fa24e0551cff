"""`make bench`: speed of the data layer and of training, written to bench/results.{json,md}.

Data: cold parse (empty cache) and warm (cached) load of a whole task, and window building, on the real
Knot_Tying copy in ../shared when present, else on the synthetic JIGSAWS (the results say which).
Training: windows/s of each task's LightningModule under a Trainer and of a plain PyTorch loop over the same
model, data and batch size, measured in the same run; recognition inference with autoregressive decoding,
with and without cached keys/values.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import lightning as L
import torch

from surgformer.bench_streaming import REPO, bench_ensemble_training, bench_streaming, mm_flops, streaming_tables
from surgformer.bench_streaming import timed as _timed
from surgformer.data.channels import Inputs
from surgformer.data.datamodule import WindowDataModule
from surgformer.data.jigsaws import load_task
from surgformer.data.synthetic import ensure_synthetic
from surgformer.data.windows import Sequences
from surgformer.paper import paper_setting
from surgformer.regimes import TASKS, make_module

SHARED = REPO.parent / "shared" / "data" / "jigsaws"


def bench_data(root: Path, task: str) -> dict:
    files = sorted((root / task / "kinematics" / "AllGestures").glob("*.txt"))
    mb = sum(f.stat().st_size for f in files) / 1e6
    with tempfile.TemporaryDirectory() as cache:
        cold, data = _timed(lambda: load_task(root, task, cache_dir=cache))
        warm, _ = _timed(lambda: load_task(root, task, cache_dir=cache), repeat=3)
    out = {"root": str(root), "task": task, "kinematics_MB": round(mb, 1), "trials": len(data.trials),
           "cold_parse_s": round(cold, 3), "cold_parse_MB_per_s": round(mb / cold, 1), "warm_load_s": round(warm, 3)}
    for name, cls in TASKS.items():
        hz = paper_setting(name)["hz"]
        span = cls.window(hz, 1.0, 1.0).span
        seqs = lambda hz=hz: Sequences.from_trials(data.trials, Inputs(arm="psm"), hz)  # noqa: E731
        t, n = _timed(lambda span=span, seqs=seqs: len(seqs().starts(span)), 3)
        out[f"windows_{name}"] = n
        out[f"window_build_{name}_s"] = round(t, 4)
    return out


def _module_and_data(task: str, cache: str, batch_size: int = 64):
    paper = paper_setting(task)
    L.seed_everything(0)
    module = make_module(task, model=paper["model"], hz=paper["hz"])
    dm = WindowDataModule(module.spec, task="Suturing", arm="psm", hz=paper["hz"], batch_size=batch_size,
                          cache_dir=cache, cv={"name": "louo", "fold": "B", "val_frac": 0.0})
    dm.setup()
    module.set_normalization(dm.feat_norm, dm.pos_norm)
    return module, dm


def bench_training(task: str, cache: str, batches: int) -> dict:
    module, dm = _module_and_data(task, cache)
    batches = batches or len(dm.train_dataloader())
    n_windows = batches * dm.batch_size

    def lightning_epoch() -> float:
        """Seconds of Lightning's steady-state epoch: the faster of two, timed from epoch start to end by a
        callback (Trainer construction and fit set-up happen once per run, not per epoch)."""
        times = []

        class EpochTimer(L.Callback):
            def on_train_epoch_start(self, trainer, pl_module):
                self.t = time.perf_counter()

            def on_train_epoch_end(self, trainer, pl_module):
                times.append(time.perf_counter() - self.t)

        with tempfile.TemporaryDirectory() as d:
            trainer = L.Trainer(max_epochs=2, limit_train_batches=batches, limit_val_batches=0, logger=
                                L.pytorch.loggers.TensorBoardLogger(d), enable_checkpointing=False,
                                enable_progress_bar=False, enable_model_summary=False, accelerator="cpu",
                                callbacks=[EpochTimer()])
            trainer.fit(module, datamodule=dm)
        return min(times)

    def plain_epoch():
        opt_cfg = module.configure_optimizers()
        opt, sched = opt_cfg["optimizer"], opt_cfg["lr_scheduler"]["scheduler"]
        module.train()
        for i, batch in enumerate(dm.train_dataloader()):
            if i == batches:
                break
            loss = module.loss(batch)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()

    plain_epoch()  # warm-up (allocator, kernels)
    t_light = lightning_epoch()
    t_plain, _ = _timed(plain_epoch, 2)
    flops = _train_step_flops(module, next(iter(dm.train_dataloader()))) * batches
    return {"task": task, "batches": batches, "lightning_windows_per_s": round(n_windows / t_light),
            "plain_windows_per_s": round(n_windows / t_plain), "lightning_over_plain": round(t_light / t_plain, 3),
            "train_GFLOP_per_s": round(flops / t_light / 1e9, 2)}


def _train_step_flops(module, batch) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        module.loss(batch).backward()
    module.zero_grad()
    return fc.get_total_flops()


def bench_decoding(cache: str, windows: int = 1280, batch_sizes=(64, 256)) -> list[dict]:
    """Greedy autoregressive decoding of the same test windows with cached keys/values and with every prefix
    recomputed, at the training batch size and at a larger evaluation batch (the cache saves O(T^2) compute,
    which per-op overhead hides at small batches)."""
    out = []
    for bs in batch_sizes:
        module, dm = _module_and_data("gesture_recog", cache, batch_size=bs)
        module.eval()
        data = [b for _, b in zip(range(windows // bs), dm.test_dataloader())]
        n = sum(len(b["k"]) for b in data)
        def run(use_cache, module=module, data=data):
            return [module.net.generate(b["k"], module.start_vector(len(b["k"]), torch.Generator().manual_seed(0)),
                                  use_cache=use_cache).argmax(-1) for b in data]

        res = {name: _timed(lambda uc=uc: run(uc), 2) for name, uc in (("cached", True), ("recompute", False))}
        same = all(torch.equal(a, b) for a, b in zip(res["cached"][1], res["recompute"][1]))
        out.append({"T_obs": dm.spec.obs, "batch": bs, "windows": n,
                    "cached_windows_per_s": round(n / res["cached"][0]),
                    "recompute_windows_per_s": round(n / res["recompute"][0]),
                    "speedup": round(res["recompute"][0] / res["cached"][0], 2), "identical_labels": same})
    return out


def bench_sweep(cache: str, epochs: int) -> dict:
    """Wall time of a whole LOUO sweep with the basic launcher and with joblib (2 workers), and what each job
    spends besides training."""
    import json as _json
    import subprocess
    import sys

    args = ["sweep=louo", "task=gesture_pred", f"trainer.max_epochs={epochs}",
            "trainer.enable_progress_bar=false", "hydra/hydra_logging=disabled", "hydra/job_logging=disabled"]
    env = {**__import__("os").environ, "SURGFORMER_CACHE": cache}
    wall, train_wall = {}, []
    with tempfile.TemporaryDirectory() as d:
        for name, extra in (("basic", []), ("joblib, 2 workers", ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"])):
            sweep = Path(d) / name.split(",")[0] / "sweep"  # separate roots: a re-run would reuse finished jobs
            t = time.perf_counter()
            subprocess.run([sys.executable, str(REPO / "train.py"), "-m", *args, *extra, f"hydra.sweep.dir={sweep}"],
                           check=True, env=env, capture_output=True, cwd=d)
            wall[name] = time.perf_counter() - t
            if name == "basic":
                train_wall = [_json.loads(p.read_text())["wall_time_s"] for p in sweep.glob("*/metrics.json")]
    t_start, _ = _timed(lambda: subprocess.run([sys.executable, "-c", "import surgformer.run"], check=True), 3)
    t_data, _ = _timed(lambda: load_task(ensure_synthetic(cache), "Suturing", cache_dir=cache), 3)
    t_model, _ = _timed(lambda: make_module("gesture_pred", model={"N": 1}, hz=10), 3)
    return {"command": "python train.py -m " + " ".join(args[:3]), "jobs": len(train_wall), "wall_s": wall,
            "overhead": {"process_start_s": round(t_start, 2), "data_load_s": round(t_data, 3),
                         "model_build_s": round(t_model, 4),
                         "train_wall_s": round(sum(train_wall) / max(len(train_wall), 1), 1)}}


def machine() -> str:
    return (f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, torch "
            f"{torch.__version__}, python {platform.python_version()}")


def window_modules(cache: str) -> dict:
    """Each task's window model at the paper's settings (what the streaming table's first rows stream)."""
    return {task: _module_and_data(task, cache)[0] for task in TASKS}


def write_streaming(out: Path, part: dict) -> None:
    """bench/streaming.{json,md}: the streaming part of a run (README's streaming line is made from the json)."""
    (out / "streaming.json").write_text(json.dumps(part, indent=2))
    (out / "streaming.md").write_text("\n".join([f"# streaming ({part['date']}; {part['machine']})", "",
                                                  *streaming_tables(part), ""]))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m surgformer.bench", description=__doc__)
    p.add_argument("--out", default=str(REPO / "bench"))
    p.add_argument("--batches", type=int, default=200, help="training batches per timed epoch (0: a whole epoch)")
    p.add_argument("--sweep-epochs", type=int, default=2, help="epochs per job in the LOUO sweep timing (0: skip)")
    p.add_argument("--only", choices=("streaming",), help="measure this part alone (written to "
                                                         "<out>/streaming.json and .md, which a whole run writes "
                                                         "too; results.* untouched)")
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    if a.only == "streaming":
        with tempfile.TemporaryDirectory() as cache:
            part = {"date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "machine": machine(),
                    "streaming": bench_streaming(cache, window_modules(cache)),
                    "ensemble_training": bench_ensemble_training(cache)}
        write_streaming(out, part)
        print((out / "streaming.md").read_text())
        return
    with tempfile.TemporaryDirectory() as cache:
        if (SHARED / "Knot_Tying").is_dir():
            data = bench_data(SHARED, "Knot_Tying")
        else:
            data = bench_data(ensure_synthetic(cache), "Suturing")
        ensure_synthetic(cache)
        training = [bench_training(t, cache, a.batches) for t in TASKS]
        decoding = bench_decoding(cache)
        streaming = bench_streaming(cache, window_modules(cache))
        ensembles = bench_ensemble_training(cache)
        peak = mm_flops(2048)
        sweep = bench_sweep(cache, a.sweep_epochs) if a.sweep_epochs else None
    results = {"date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "machine": machine(),
               "data": data, "training": training, "recognition_decoding": decoding, "streaming": streaming,
               "ensemble_training": ensembles, "peak_mm_GFLOP_per_s": round(peak / 1e9, 1)}
    if sweep:
        results["sweep"] = sweep
    write_streaming(out, {k: results[k] for k in ("date", "machine", "streaming", "ensemble_training")})
    (out / "results.json").write_text(json.dumps(results, indent=2))
    (out / "results.md").write_text(render(results))
    print(render(results))


def render(r: dict) -> str:
    d = r["data"]
    lines = [f"# surgformer benchmarks ({r['date']}; {r['machine']})", "",
             f"Data: {d['task']} at {d['root']} ({d['trials']} trials, {d['kinematics_MB']} MB of kinematics text)", "",
             "| measure | value | target |", "|---|---|---|",
             f"| cold parse, whole task | {d['cold_parse_s']} s = {d['cold_parse_MB_per_s']} MB/s | >= 20 MB/s |",
             f"| warm (cached) load, whole task | {d['warm_load_s']} s | < 0.5 s |"]
    for t in TASKS:
        lines.append(f"| build {d[f'windows_{t}']} windows ({t}) | {d[f'window_build_{t}_s']} s | |")
    lines += ["", "Training on the synthetic data (paper's N/heads per task, batch 64), same run:", "",
              "| task | Lightning windows/s | plain loop windows/s | Lightning time / plain time (target <= 1.15) "
              "| training GFLOP/s | share of the torch.mm peak |", "|---|---|---|---|---|---|"]
    peak = r["peak_mm_GFLOP_per_s"]
    lines += [f"| {t['task']} | {t['lightning_windows_per_s']} | {t['plain_windows_per_s']} | "
              f"{t['lightning_over_plain']} | {t['train_GFLOP_per_s']} | {t['train_GFLOP_per_s'] / peak:.1%} |"
              for t in r["training"]]
    lines += ["", f"Machine limit: a 2048x2048 float32 torch.mm runs at {peak} GFLOP/s in the same run.", "",
              *streaming_tables(r)]
    lines += ["", "Recognition inference, greedy autoregressive decoding of T_obs steps, cached keys/values versus "
              "recomputing every prefix (target >= 3x, identical labels):", "",
              "| T_obs | batch | windows | cached windows/s | recompute windows/s | speedup | identical labels |",
              "|---|---|---|---|---|---|---|"]
    lines += [f"| {c['T_obs']} | {c['batch']} | {c['windows']} | {c['cached_windows_per_s']} | "
              f"{c['recompute_windows_per_s']} | {c['speedup']}x | {c['identical_labels']} |"
              for c in r["recognition_decoding"]]
    lines.append("")
    if "sweep" in r:
        w = r["sweep"]
        lines += [f"LOUO sweep ({w['command']}; {w['jobs']} jobs):", "",
                  "| launcher | wall time | per job |", "|---|---|---|"]
        lines += [f"| {k} | {v:.1f} s | {v / w['jobs']:.1f} s |" for k, v in w["wall_s"].items()]
        o = w["overhead"]
        lines += ["", f"Per-job overhead next to training: process start and imports {o['process_start_s']} s, "
                  f"data load (cached) {o['data_load_s']} s, model build {o['model_build_s']} s; "
                  f"train()'s own wall time per job (training, test, plots) {o['train_wall_s']} s.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
