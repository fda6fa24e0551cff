"""The three tasks, as thin LightningModules around one model each (surgformer/tasks/base.py says what a task
owns). TASKS is the registry the config's `task.name` picks from."""

from surgformer.tasks.base import TaskModule, noam
from surgformer.tasks.prediction import GesturePrediction
from surgformer.tasks.recognition import GestureRecognition
from surgformer.tasks.trajectory import TrajectoryPrediction

TASKS = {"gesture_recog": GestureRecognition, "gesture_pred": GesturePrediction, "traj_pred": TrajectoryPrediction}

__all__ = ["TASKS", "GesturePrediction", "GestureRecognition", "TaskModule", "TrajectoryPrediction", "noam"]
