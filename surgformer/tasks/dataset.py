"""What a task module knows of the recordings it was trained on: their layout (data=table's column map, or
JIGSAWS's), the columns it reads of them (`inputs`), the dataset's class names, and a raw frame of them
normalised as in training. A mixin of TaskModule, kept in the checkpoint with it."""

from __future__ import annotations

import torch

from surgformer.data.channels import JIGSAWS, Inputs
from surgformer.data.schema import GESTURE_NAMES, M_TO_MM
from surgformer.data.table_map import TableSpec


class DatasetView:
    """Reads the module's hparams (arm, features, bodies, track), n_feat, n_classes and normalisation buffers."""

    @property
    def layout(self) -> dict | None:
        """data=table's column map as trained (None: JIGSAWS's layout), kept in the checkpoint; read once."""
        return self._layout

    @layout.setter
    def layout(self, table: dict | None) -> None:
        self._table = None if table is None else TableSpec.from_config(table)
        self._layout = None if table is None else self._table.as_dict()
        self.__dict__.pop("_frame_cols", None)  # the streamed frame's columns follow the layout

    @property
    def inputs(self) -> Inputs:
        """What the model reads of its recordings' layout (data.arm, features, bodies, track)."""
        h, layout = self.hparams, self._table.layout if self._table else JIGSAWS
        return Inputs(layout, h.arm, h.get("features", "group"), h.get("bodies"), h.get("track"))

    @property
    def class_names(self) -> list[str]:
        """Each class's name as the dataset writes it (data.table.gestures / background; JIGSAWS: G0..G15)."""
        return self._table.names() if self._table else list(GESTURE_NAMES[: self.n_classes])

    @property
    def background(self) -> int | None:
        """Class 0 where the dataset declares a label of no gesture (scored also without it), else None."""
        return 0 if self._table and self._table.background is not None else None

    def normalise_frame(self, frame: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A raw frame of the layout's columns -> (normalised model features, normalised tooltip positions)."""
        exporting = torch.compiler.is_exporting()  # a graph export's tensors must not be kept
        if exporting or not hasattr(self, "_frame_cols"):  # built once: this runs on every streamed frame
            inp = self.inputs
            n_task = self.n_feat - inp.width  # a pooled model's task indicator: this is its target task
            cols = (torch.tensor(inp.columns), torch.tensor(inp.position_columns),
                    torch.eye(n_task)[0] if n_task else None)
            if exporting:
                return self._normalised(frame, *cols)
            self._frame_cols = cols
        return self._normalised(frame, *self._frame_cols)

    def _normalised(self, frame, feature_cols, position_cols, task_code):
        k = frame[..., feature_cols]  # [..., n_feat] of a frame or a trial [..., layout width]
        if task_code is not None:
            k = torch.cat([k, task_code.expand(*k.shape[:-1], -1)], -1)
        k = (k - self.feat_mean) / self.feat_std
        p = (frame[..., position_cols] * M_TO_MM - self.pos_mean) / self.pos_std
        return k, p
