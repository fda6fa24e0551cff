"""Lightning callbacks that conf/callbacks/ can add (besides Lightning's own)."""

from __future__ import annotations

import logging
import sys
import time

import lightning as L

log = logging.getLogger("surgformer")


class EpochLog(L.Callback):
    """One line per epoch where no progress bar is shown (logs written to a file, or
    trainer.enable_progress_bar=false): the training loss, the monitored validation metric (`monitor`, the
    task's) and the time; every other metric goes to the loggers. `always=true` prints it beside the bar too."""

    def __init__(self, monitor: str | None = None, always: bool = False):
        self.monitor, self.always, self.t0 = monitor, always, 0.0

    def on_train_epoch_start(self, trainer, pl_module):
        self.t0 = time.perf_counter()

    def on_train_epoch_end(self, trainer, pl_module):
        shown = trainer.progress_bar_callback is not None and sys.stderr.isatty()
        if shown and not self.always:
            return
        m = trainer.callback_metrics
        parts = [f"{name} {float(m[key]):.4f}" for key, name in (("train/loss_epoch", "train/loss"),
                                                                  (self.monitor, self.monitor)) if key in m]
        log.info("epoch %d/%d: %s (%.1f s)", trainer.current_epoch + 1, trainer.max_epochs, ", ".join(parts),
                 time.perf_counter() - self.t0)
