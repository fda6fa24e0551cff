"""Figures written as PNG files and to TensorBoard: gesture timelines of test trials, tooltip paths, and
trajectory errors per gesture."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # headless: runs on clusters and CI

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from surgformer.data.schema import N_CLASSES  # noqa: E402

# tab20's strong colours first, then its light ones: neighbouring gesture ids get different hues
_TAB20 = plt.get_cmap("tab20").colors
COLORS = ListedColormap([_TAB20[i] for i in list(range(0, 20, 2)) + list(range(1, 20, 2))][:N_CLASSES])


def gesture_timeline(rows: dict[str, np.ndarray], hz: int, title: str, names: list[str] | None = None):
    """One row per labelling (estimates on top, the ground truth last), as in the paper's figures; one colour a
    gesture, named as the dataset names it (`names`: class k's; G<k> by default). Frames labelled -1 (no
    estimate, e.g. before the first full window) are left white."""
    kinds = list(rows)
    grid = np.ma.masked_less(np.stack([np.asarray(rows[k], dtype=float) for k in kinds]), 0)
    n = grid.shape[1]
    fig, ax = plt.subplots(figsize=(12, 0.6 + 0.55 * len(kinds)))
    ax.imshow(grid, aspect="auto", cmap=COLORS, vmin=-0.5, vmax=N_CLASSES - 0.5, interpolation="nearest",
              extent=(0, n / hz, len(kinds) - 0.5, -0.5))
    ax.set_yticks(range(len(kinds)), kinds)
    ax.set_xlabel("time (s)")
    ax.set_title(title)
    present = sorted({int(g) for k in kinds for g in np.unique(rows[k]) if g >= 0})
    ax.legend(handles=[Patch(color=COLORS(g), label=names[g] if names else f"G{g}") for g in present], loc="upper left",
              bbox_to_anchor=(1.0, 1.0), fontsize=7, frameon=False)
    fig.tight_layout()
    return fig


def per_gesture_errors(gestures: list[int], bars: dict[str, list[float]], counts: list[int], metric: str,
                       title: str, names: list[str] | None = None):
    """Bars of a trajectory error per gesture being performed: the model beside its baselines (one bar each)."""
    fig, ax = plt.subplots(figsize=(max(5, 0.25 * len(bars) * len(gestures) + 2), 3.2))
    x, w = np.arange(len(gestures)), 0.8 / len(bars)
    colours = ["tab:red", "tab:gray", "tab:blue", "tab:green", "tab:orange"]
    for i, (name, values) in enumerate(bars.items()):
        ax.bar(x + (i - (len(bars) - 1) / 2) * w, values, w, label=name, color=colours[i % len(colours)])
    ax.set_xticks(x, [f"{names[g] if names else f'G{g}'}\n(n={c})" for g, c in zip(gestures, counts)], fontsize=8)
    ax.set_ylabel(f"{metric} (mm)")
    ax.set_title(title)
    ax.legend(fontsize=7)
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


def reliability(points: list[tuple[float, float, int]], title: str):
    """A reliability diagram: per bin of predicted chance, the observed frequency (marker size: windows)."""
    fig, ax = plt.subplots(figsize=(3.6, 3.4))
    ax.plot([0, 1], [0, 1], color="0.7", lw=1, label="calibrated")
    if points:
        pred, seen, n = zip(*points)
        ax.scatter(pred, seen, s=[10 + 60 * k / max(n) for k in n], zorder=3, label="model")
        ax.plot(pred, seen, lw=1)
    ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="predicted chance", ylabel="observed frequency")
    ax.set_title(title, fontsize=8)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def trajectory_modes(held: np.ndarray, true: np.ndarray, modes: np.ndarray, weights: np.ndarray,
                     sigma: np.ndarray, title: str):
    """A few windows, the right tooltip seen from above (x, y in mm): the observed position, the true path, the
    K hypotheses (opacity: weight) and each one's 90% region at the horizon (an ellipse of its spread)."""
    from matplotlib.patches import Ellipse

    n = len(true)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.2), squeeze=False)
    r = 2.146  # the 90% radius of a 2-D standard normal
    for ax, h, tr, ms, w, sg in zip(axes[0], held, true, modes, weights, sigma):
        ax.plot(*np.r_[h[None, 3:5], tr[:, 3:5]].T, color="k", lw=1.5, label="true")
        for k, (m, wk, s) in enumerate(zip(ms, w, sg)):
            alpha = 0.25 + 0.75 * wk / w.max()
            ax.plot(*np.r_[h[None, 3:5], m[:, 3:5]].T, color="tab:red", lw=1, alpha=alpha,
                    label="hypotheses" if k == 0 else None)
            ax.add_patch(Ellipse(m[-1, 3:5], 2 * r * s[3], 2 * r * s[4], fill=False, color="tab:red", alpha=alpha,
                                 lw=0.8))
        ax.plot(*h[3:5], "ko", ms=3)
        ax.set_aspect("equal", "datalim")
        ax.set_xlabel("x (mm)", fontsize=8)
    axes[0, 0].set_ylabel("y (mm)", fontsize=8)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig
