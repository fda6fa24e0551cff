"""Hydra entry point: `python train.py [overrides]`, `python train.py -m <sweeps>`."""

import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from surgformer.config import implied_model, register_resolvers
from surgformer.sweep import run_job

register_resolvers()
CONF = Path(__file__).resolve().parent / "conf"


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> float:
    return run_job(cfg)


if __name__ == "__main__":
    sys.argv[1:] = implied_model(sys.argv[1:], CONF)
    main()
