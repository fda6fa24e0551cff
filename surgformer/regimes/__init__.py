"""Two regimes, three tasks: `make_module(task, model=..., ...)` builds the task's LightningModule for the regime
of the configured model (window/: one window at a time; trial/: the whole trial; a file per task in each), the
only place that chooses between them."""

from surgformer.errors import ConfigError
from surgformer.models import model_regime
from surgformer.regimes.trial.prediction import TrialPrediction
from surgformer.regimes.trial.recognition import TrialRecognition
from surgformer.regimes.trial.trajectory import TrialTrajectory
from surgformer.regimes.window.prediction import WindowPrediction
from surgformer.regimes.window.recognition import WindowRecognition
from surgformer.regimes.window.trajectory import WindowTrajectory
from surgformer.tasks import TASKS, TaskModule
from surgformer.tasks.options import Options

MODULES = {"window": {c.NAME: c for c in (WindowRecognition, WindowPrediction, WindowTrajectory)},
           "trial": {c.NAME: c for c in (TrialRecognition, TrialPrediction, TrialTrajectory)}}


def module_class(task: str, model: dict | None) -> type[TaskModule]:
    if task not in TASKS:
        raise ConfigError(f"task.name must be one of {sorted(TASKS)}, got {task!r}")
    return MODULES[model_regime(model or {})][task]


PLAN = {"model", "hz", "t_obs", "t_pred", "n_feat", "n_classes", "ensemble"}  # what the network is built from
SETUP = PLAN | {"optim", "seed", "arm", "features", "bodies", "track", "table"}


def make_module(task: str, options: Options | dict | None = None, **setup) -> TaskModule:
    """The task's module for `setup["model"]` (the paper's window Transformer when none is given): the options
    resolved and the window planned, the regime's network built from them, the module handed the finished
    network. `options`: the task's options object, or a dict of them (checked); a script or test may also name
    options beside the setup (`make_module("gesture_pred", hz=10, head="duration")`)."""
    cls = module_class(task, setup.get("model"))
    if not isinstance(options, Options):
        loose = {k: setup.pop(k) for k in list(setup) if k in cls.OPTIONS.fields()}
        options = cls.OPTIONS.parse({**(options or {}), **loose})
    unknown = sorted(set(setup) - SETUP)
    if unknown:
        cls.OPTIONS.parse({unknown[0]: None})  # names it as a misspelt option
    shape = cls.plan(options, **{k: setup.pop(k) for k in PLAN if k in setup})
    return cls(cls.build_net(shape), shape, **setup)


__all__ = ["MODULES", "TASKS", "make_module", "module_class"]
