"""Figures written as PNG files and to TensorBoard: gesture timelines and tooltip paths of a test trial."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # headless: runs on clusters and CI

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from surgformer.data.jigsaws import N_CLASSES  # noqa: E402

# tab20's strong colours first, then its light ones: neighbouring gesture ids get different hues
_TAB20 = plt.get_cmap("tab20").colors
COLORS = ListedColormap([_TAB20[i] for i in list(range(0, 20, 2)) + list(range(1, 20, 2))][:N_CLASSES])


def gesture_timeline(frames: np.ndarray, pred: np.ndarray, true: np.ndarray, hz: int, title: str):
    """Two rows, as in the paper's figures: the estimate on top, the ground truth below; one colour a gesture.
    Frames with no estimate (e.g. before the first full window) are left white."""
    n = int(frames.max()) + 1
    rows = np.full((2, n), np.nan)
    rows[0, frames], rows[1, frames] = pred, true
    fig, ax = plt.subplots(figsize=(12, 2.2))
    ax.imshow(np.ma.masked_invalid(rows), aspect="auto", cmap=COLORS, vmin=-0.5, vmax=N_CLASSES - 0.5,
              interpolation="nearest", extent=(0, n / hz, 1.5, -0.5))
    ax.set_yticks([0, 1], ["estimate", "ground truth"])
    ax.set_xlabel("time (s)")
    ax.set_title(title)
    present = sorted(set(np.asarray(pred).tolist()) | set(np.asarray(true).tolist()))
    ax.legend(handles=[Patch(color=COLORS(g), label=f"G{g}") for g in present], loc="upper left",
              bbox_to_anchor=(1.0, 1.0), fontsize=7, frameon=False)
    fig.tight_layout()
    return fig


def trajectory_paths(frames: np.ndarray, pred: np.ndarray, true: np.ndarray, hz: int, title: str):
    """Predicted (1 s ahead) against true tooltip x, y, z of both arms, in mm."""
    fig, axes = plt.subplots(2, 3, figsize=(12, 5), sharex=True)
    t = frames / hz
    for arm in range(2):
        for a, axis in enumerate("xyz"):
            ax = axes[arm, a]
            ax.plot(t, true[:, 3 * arm + a], color="k", lw=1, label="true")
            ax.plot(t, pred[:, 3 * arm + a], color="tab:red", lw=1, label="predicted")
            ax.set_title(f"{'left' if arm == 0 else 'right'} {axis} (mm)", fontsize=9)
    axes[1, 0].set_xlabel("time (s)")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return fig
