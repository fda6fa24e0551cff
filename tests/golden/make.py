"""Golden figures of each task's default (and its window Transformer) on tiny synthetic runs: a redesign must
give these metrics to the digit (tests/test_golden.py). `python tests/golden/make.py` rewrites metrics.json from
the code in place; do that only for a change that is meant to move figures, and say so in the commit."""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

CASES = {  # name: overrides (each task's default model and its window Transformer, a short run)
    "recog": ["task=gesture_recog", "trainer.max_epochs=2"],
    "recog_window": ["task=gesture_recog", "+experiment=window_recog", "trainer.max_epochs=1",
                     "trainer.limit_train_batches=10", "trainer.limit_test_batches=5"],
    "pred": ["task=gesture_pred", "trainer.max_epochs=2"],
    "pred_window": ["task=gesture_pred", "+experiment=window_pred", "model.N=1", "trainer.max_epochs=1",
                    "trainer.limit_train_batches=10", "trainer.limit_test_batches=5"],
    "traj": ["task=traj_pred", "trainer.max_epochs=2"],
    "traj_modes": ["task=traj_pred", "task.options.modes=3", "ensemble=1", "trainer.max_epochs=2"],
    "traj_window": ["task=traj_pred", "+experiment=window_traj", "trainer.max_epochs=1",
                    "trainer.limit_train_batches=10", "trainer.limit_test_batches=5"],
}
COMMON = ["data.synthetic.trials_per_user=2", "data.synthetic.max_seconds=12", "trainer.enable_progress_bar=false",
          "optim.warmup=100", "logger=csv"]
KEEP = ("test/", "baseline/", "val/")  # the figures compared


def run(name: str, out: Path) -> dict[str, float]:
    """The case's metrics: every finite test, baseline and validation figure its metrics.json holds."""
    import math

    import torch
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    import surgformer
    from surgformer.config import register_resolvers
    from surgformer.run import train

    torch.set_num_threads(1)
    register_resolvers()
    conf = Path(surgformer.__file__).resolve().parents[1] / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = compose("train", overrides=[*COMMON, *CASES[name]])
    OmegaConf.set_struct(cfg, False)
    cfg.paths.output_dir = str(out)
    train(cfg, console=False)
    rec = json.loads((out / "metrics.json").read_text())
    figures = {**rec["metrics"], **{f"val/{k.split('/', 1)[1]}": v for k, v in rec["validation"].items()}}
    return {k: round(float(v), 6) for k, v in sorted(figures.items())
            if k.startswith(KEEP) and isinstance(v, (int, float)) and math.isfinite(v)}


if __name__ == "__main__":
    names = sys.argv[1:] or list(CASES)
    path = Path(__file__).with_name("metrics.json")
    found = json.loads(path.read_text()) if path.is_file() else {}
    for name in names:
        with tempfile.TemporaryDirectory() as d:
            found[name] = run(name, Path(d))
        print(name, len(found[name]), "figures", flush=True)
    path.write_text(json.dumps(found, indent=1, sort_keys=True) + "\n")
