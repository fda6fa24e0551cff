"""Two regimes, three tasks: `make_module(task, model=..., ...)` builds the task's LightningModule for the regime
of the configured model (window.py: one window at a time; trial.py: the whole trial), the only place that
chooses between them."""

from surgformer.errors import ConfigError
from surgformer.models import model_regime
from surgformer.regimes import trial, window
from surgformer.tasks import TASKS, TaskModule

MODULES = {"window": window.MODULES, "trial": trial.MODULES}


def module_class(task: str, model: dict | None) -> type[TaskModule]:
    if task not in TASKS:
        raise ConfigError(f"task.name must be one of {sorted(TASKS)}, got {task!r}")
    return MODULES[model_regime(model or {})][task]


def make_module(task: str, **hparams) -> TaskModule:
    """The task's module for `hparams["model"]` (the paper's window Transformer when none is given)."""
    return module_class(task, hparams.get("model"))(**hparams)


__all__ = ["MODULES", "TASKS", "make_module", "module_class"]
