"""Lightning callbacks that conf/callbacks/ can add (besides Lightning's own)."""

from __future__ import annotations

import logging
import sys
import time

import lightning as L

log = logging.getLogger("surgformer")


class EpochLog(L.Callback):
    """One line per epoch (training loss, validation metrics, time) where no progress bar is shown: logs written
    to a file, or trainer.enable_progress_bar=false. `always=true` prints it beside the bar too."""

    def __init__(self, always: bool = False):
        self.always, self.t0 = always, 0.0

    def on_train_epoch_start(self, trainer, pl_module):
        self.t0 = time.perf_counter()

    def on_train_epoch_end(self, trainer, pl_module):
        shown = trainer.progress_bar_callback is not None and sys.stderr.isatty()
        if shown and not self.always:
            return
        m = {k: float(v) for k, v in trainer.callback_metrics.items() if k == "train/loss_epoch" or
             (k.startswith("val/") and k != "val/loss")}
        text = ", ".join(f"{k.removesuffix('_epoch')} {v:.4f}" for k, v in sorted(m.items()))
        log.info("epoch %d/%d: %s (%.1f s)", trainer.current_epoch + 1, trainer.max_epochs, text,
                 time.perf_counter() - self.t0)
