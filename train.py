"""Hydra entry point: `python train.py [overrides]`, `python train.py -m <sweeps>`."""

import sys

import hydra
from omegaconf import DictConfig

from surgformer import sweep
from surgformer.config import implied_model, register_resolvers
from surgformer.files import CONF
from surgformer.sweep import run_job

register_resolvers()


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> float:
    return run_job(cfg)


if __name__ == "__main__":
    sys.argv[1:] = implied_model(sys.argv[1:], CONF)
    try:
        main()
    except SystemExit as e:  # Hydra exits 1 for its own config errors (an unknown key or option): those are 2
        if e.code == 1 and not sweep.started:
            raise SystemExit(sweep.EXIT_USAGE) from None
        raise
