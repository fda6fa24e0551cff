"""Hydra entry point: `python train.py [overrides]`, `python train.py -m <sweeps>`."""

import sys
from pathlib import Path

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


def blocked_dir(args: list[str]) -> str | None:
    """The error for a hydra.run.dir / hydra.sweep.dir under a regular file (Hydra would raise a traceback)."""
    for a in args:
        key, _, value = a.partition("=")
        if key in ("hydra.run.dir", "hydra.sweep.dir") and value:
            path = Path(value)
            file = next((d for d in (path, *path.parents) if d.exists() and not d.is_dir()), None)
            if file is not None:
                return f"{key}={value}: {file} is a file, not a folder"
    return None


if __name__ == "__main__":
    sys.argv[1:] = implied_model(sys.argv[1:], CONF)
    if (err := blocked_dir(sys.argv[1:])) is not None:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(sweep.EXIT_USAGE)
    try:
        main()
    except SystemExit as e:  # Hydra exits 1 for its own config errors (an unknown key or option): those are 2
        if e.code == 1 and not sweep.started:
            raise SystemExit(sweep.EXIT_USAGE) from None
        raise
