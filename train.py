"""Hydra entry point: `python train.py [overrides]`, `python train.py -m <sweeps>`."""

import hydra
from omegaconf import DictConfig

from surgformer.sweep import register_resolvers, run_job

register_resolvers()


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> float:
    return run_job(cfg)


if __name__ == "__main__":
    main()
