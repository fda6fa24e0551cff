"""The three tasks, as thin LightningModules around one model each (surgformer/tasks/base.py says what a task
owns). TASKS maps the config's `task.name` to its task; `surgformer.regimes.make_module` combines it with the
regime of the configured model."""

from surgformer.tasks.base import TaskModule
from surgformer.tasks.prediction import GesturePrediction
from surgformer.tasks.recognition import GestureRecognition
from surgformer.tasks.trajectory import TrajectoryPrediction

TASKS = {c.NAME: c for c in (GestureRecognition, GesturePrediction, TrajectoryPrediction)}

__all__ = ["TASKS", "GesturePrediction", "GestureRecognition", "TaskModule", "TrajectoryPrediction"]
