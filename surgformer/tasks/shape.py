"""What a task module and its network are built from, planned before either exists (`TaskModule.plan`): the
regime builds the network from it, the module is handed both."""

from __future__ import annotations

import dataclasses

from surgformer.data.windows import WindowSpec
from surgformer.tasks.options import Options


@dataclasses.dataclass(frozen=True)
class Shape:
    """What a task module and its network are built from, known before either exists (TaskModule.plan)."""
    options: Options  # as built (TaskModule.resolve); test-time changes go to the module's own `options`
    spec: WindowSpec
    model: dict
    hz: int
    t_obs: float
    t_pred: float
    n_feat: int
    n_classes: int
    ensemble: int

    def setup(self) -> dict:
        """The hyperparameters a checkpoint keeps to plan it again (checkpoints.load_module)."""
        return {"model": dict(self.model), "hz": self.hz, "t_obs": self.t_obs, "t_pred": self.t_pred,
                "n_feat": self.n_feat, "n_classes": self.n_classes, "ensemble": self.ensemble,
                "options": self.options.as_dict()}
