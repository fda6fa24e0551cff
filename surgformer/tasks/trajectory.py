"""Trajectory prediction: where both tooltips are over the next T_pred samples, in mm.

The task's own: its options, the damped constant-velocity guess and its damping, the trivial baselines, the
errors by gesture and the plots. How each regime reads, predicts and streams lives in surgformer/regimes/."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from surgformer import forecasts, plots
from surgformer.metrics import D_COLUMNS, tooltip_distance, trajectory_errors, with_distance
from surgformer.tasks.base import TaskModule
from surgformer.tasks.options import Options, option

DAMPING_GRID = np.round(np.arange(0.0, 1.0001, 0.05), 2)
POINTS = ("mode", "mean")  # a K-mode forecast's one path: the most likely mode's, or the mixture's mean


def damped_sum(alpha: float | torch.Tensor, steps: int) -> torch.Tensor:
    """[steps]: sum_{i=1..j} alpha^i for j = 1..steps, the multiples of the last velocity a damped
    constant-velocity guess moves by (alpha 1: constant velocity; 0: constant position)."""
    a = torch.as_tensor(alpha, dtype=torch.float64)
    return torch.cumsum(a ** torch.arange(1, steps + 1, dtype=torch.float64), 0)


@dataclass(frozen=True)
class TrajectoryOptions(Options):
    TASK = "traj_pred"

    residual: bool = option(False, "predict the displacement from the last observed position (not in the paper)")
    relative: bool = option(True, "every position input relative to the last observed one (window models) or as "
                            "per-frame displacements (whole-trial models): where a surgeon works does not matter")
    damped: bool = option(True, "predict the correction to a damped constant-velocity guess (damping fitted on the "
                          "training users)")
    modes: int = option(1, "whole-trial models: K > 1 weighted hypotheses of the path with a spread per step, "
                        "trained by their likelihood; adds best-of-K, endpoint NLL and 50/90% coverage", lo=1)
    hypotheses: str = option("cover", "K > 1: the K paths best-of-K scores: K that spread over the mixture (cover) "
                             "or its K most likely modes (top)", choices=forecasts.HYPOTHESES, test_time=True)
    point: str = option("mean", "K > 1: the point forecast is the mixture's mean (mean) or its most likely mode "
                        "(mode)", choices=POINTS, test_time=True)
    correction_scale: float = option(1.0, "whole-trial models, test time: the learnt correction to the guess times "
                                     "this (1: the model's own, 0: the guess alone)", lo=0.0, hi=1.0, test_time=True)
    calibrate: bool = option(True, "after training, choose the test-time options on the run's validation trials "
                             "(surgformer/calibrate.py); false: keep the values set here")


class TrajectoryPrediction(TaskModule):
    """[K, onehot G] observed and [P observed, onehot G future] -> P over the next T_pred samples (the paper's
    window Transformer; a whole-trial model forecasts at every frame from the trial so far); its options are
    TrajectoryOptions. The future gestures are ground truth here (the paper's row); the cascade feeds the
    gesture predictor's estimates. L2 loss summed over T_pred; metrics in mm: the paper's per axis and d at the
    last step, FDE and ADE; with `modes` K > 1 (a mixture of Gaussians over paths) the forecast's own metrics
    (best-of-K, likelihood and coverage of the true endpoint) come beside the baselines' (forecasts.py)."""

    NAME = "traj_pred"
    OPTIONS = TrajectoryOptions
    STREAM_INPUTS = ("gesture", "future")
    RIVALS = {m: ("damped_velocity", "constant_velocity") for m in ("test/fde", "test/ade")}

    def init_task(self):
        super().init_task()
        o = self.options
        self.residual, self.relative, self.damped = o.residual or o.relative or o.damped, o.relative, o.damped
        self.register_buffer("damping", torch.tensor(0.0))
        kinds = self.inputs.kinds  # the layout of data=table is set later (fit_to), but not its kinds' order
        self.register_buffer("pos_feats", torch.tensor([i for i, (_, f, _) in enumerate(kinds) if f == "pos"]),
                             persistent=False)

    @property
    def modes(self) -> int:
        return self.options.modes

    @property
    def CALIBRATE(self):  # calibrate.py: the correction's shrinkage toward the guess; K modes: the point forecast
        return (("correction_scale", (0.0, 0.25, 0.5, 0.75, 1.0), "fde"),) + (
            (("point", POINTS, "fde"),) if self.modes > 1 else ())

    def tested_windows(self, dm):
        """The last test loop's windows' FDE (mm, both tooltips' mean) and their last observed samples."""
        o = self.window_outputs()
        fde = tooltip_distance(torch.from_numpy(o["pred"]), torch.from_numpy(o["true"])).mean(-1).numpy()
        return {"fde": fde}, dm.seqs.offsets[o["trial"]] + o["t"] + dm.spec.obs - 1

    def best_of_k(self, modes: np.ndarray, logw: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The K paths (and log weights) best-of-K reads from a mixture in mm, an ensemble's M x K modes too."""
        return forecasts.choose_hypotheses(modes, logw, sigma, self.modes, self.options.hypotheses)

    def headline(self):
        base = [f"baseline/{b}/{m}" for b in ("constant_position", "constant_velocity", "damped_velocity")
                for m in ("fde", "mae_d")]
        k = self.baseline_modes
        uncertain = [f"test/min_fde@{k}", f"baseline/damped_velocity_{k}/min_fde@{k}", "test/endpoint_nll",
                     "baseline/damped_velocity_gaussian/endpoint_nll", "test/coverage@90",
                     "baseline/damped_velocity_gaussian/coverage@90"] if self.modes > 1 else []
        return ["test/fde", "test/ade", "test/mae_d", "test/mae_d1", "test/mae_d2", "test/rmse_d1", "test/rmse_d2",
                *base, *uncertain]

    @property
    def baseline_modes(self) -> int:
        """How many hypotheses the best-of-K baseline gets: the model's K (5 for a one-path model)."""
        return self.modes if self.modes > 1 else 5

    def fit_to(self, dm):
        super().fit_to(dm)
        self.damping.fill_(fit_damping(dm))

    def to_mm(self, p: torch.Tensor) -> torch.Tensor:
        return p * self.pos_std + self.pos_mean

    def guess(self, last: torch.Tensor, before: torch.Tensor) -> torch.Tensor:
        """[...,6] x2 -> [...,T_pred,6]: the damped constant-velocity guess of the displacement (0 unless damped)."""
        if not self.damped:
            return torch.zeros(*last.shape[:-1], self.spec.pred, 6, device=last.device)
        return (last - before)[..., None, :] * damped_sum(self.damping, self.spec.pred).to(last)[:, None]

    def paths(self, dm, current: dict[int, np.ndarray] | None = None,
              future: dict[int, np.ndarray] | None = None) -> tuple[dict[int, np.ndarray], dict[int, tuple]]:
        """Each test trial's predicted path [n, T_pred, 6] in mm at every sample that ends a window (NaN
        elsewhere), fed the ground truth (None) or the estimates: `current` labels per trial and `future`, the
        forecast [n, T_pred] made at each sample (GesturePrediction.forecast); windows lacking one get none.
        With modes (task.options.modes > 1), also per test trial its windows' last observed samples t and their
        mixtures at the horizon in mm (paths [len(t), K, T_pred, 6], log weights [len(t), K], endpoint spreads
        [len(t), K, 6]), as the test keeps them; {} for one path."""
        raise NotImplementedError

    def no_paths(self, dm) -> dict[int, np.ndarray]:
        """paths() before any is filled in: NaN at every sample of every test trial."""
        return {i: np.full((dm.seqs.length(i), self.spec.pred, 6), np.nan)
                for i in dm.trial_split.test}

    def window_outputs(self) -> dict[str, np.ndarray]:
        """The last predicted step of every test window: trial, t (the window's first observed sample), pred,
        true, gesture (performed then), held (the last observed position); the regime gathers them."""
        raise NotImplementedError

    def analyse(self, dm, out):
        o = self.window_outputs()
        metrics, fig = per_gesture(o, dm, float(self.damping), self.class_names)
        figures = {f"test/{self.NAME}_errors_by_gesture": fig}
        if "modes" in o:  # the forecast's own uncertainty, on the same windows as the baselines'
            k = self.modes
            ade, fde = forecasts.min_of_k(self.best_of_k(o["modes"], o["logw"], o["sigma"])[0], o["true_path"])
            args = (o["true"], o["modes"][:, :, -1], o["sigma"], o["logw"])
            metrics |= {f"test/min_ade@{k}": float(ade.mean()), f"test/min_fde@{k}": float(fde.mean()),
                        "test/endpoint_nll": float(forecasts.endpoint_nll(*args).mean()),
                        **{f"test/coverage@{round(100 * lv)}": c for lv, c in forecasts.coverage(*args).items()}}
            # four windows where the true path moves most: where several hypotheses matter
            show = np.argsort(-np.abs(o["true"] - o["held"]).sum(1))[:4]
            figures[f"test/{self.NAME}_modes"] = plots.trajectory_modes(
                o["held"][show], o["true_path"][show], o["modes"][show], np.exp(o["logw"][show]), o["sigma"][show],
                f"{o['modes'].shape[1]} hypotheses, their 90% regions at {self.spec.pred / self.hz:g} s, right tooltip")
        trial = int(o["trial"].min())
        sel = o["trial"] == trial
        name = dm.seqs.names[trial]
        figures[f"test/{self.NAME}_{name}"] = plots.trajectory_paths(
            o["t"][sel] + dm.spec.obs + dm.spec.pred - 1, o["pred"][sel], o["true"][sel], dm.hz,
            f"{name}: tooltip positions {dm.spec.pred / dm.hz:g} s ahead")
        return metrics, figures

    def baselines(self, dm):
        """On the test windows, in mm: constant position (the last observed position held), constant velocity
        (the last step extrapolated) and damped constant velocity (damping fitted on the training users)."""
        true, guesses = baseline_paths(dm, "test", float(self.damping))
        out = {k: v for name, g in guesses.items() for k, v in trajectory_errors(g, true, f"baseline/{name}/").items()}
        return out | uncertain_baselines(dm, float(self.damping), self.baseline_modes, (true, guesses))

    def describe(self, out: dict) -> str:
        last = out["future_positions_mm"][-1]
        return f"in {self.spec.pred / self.hz:g} s (mm): " + " ".join(f"{v:.1f}" for v in last)


def diff(x: torch.Tensor) -> torch.Tensor:
    """Per-frame change along time [B,T,...] (0 at a trial's first frame): translation does not change it."""
    return torch.cat([torch.zeros_like(x[:, :1]), x[:, 1:] - x[:, :-1]], 1)


def baseline_paths(dm, part: str, damping: float) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """True future paths [N,T_pred,6] (mm) of the part's windows and the trivial guesses of them."""
    pos = torch.from_numpy(dm.seqs.pos).double()  # mm, not normalised
    s, starts = dm.spec, getattr(dm.split, part)
    last_i = s.last_observed(starts)
    fut = torch.from_numpy(last_i[:, None] + 1 + np.arange(s.pred))
    return pos[fut], trivial_guesses(pos[last_i], pos[last_i - 1], damping, s.pred)


def trivial_guesses(last: torch.Tensor, before: torch.Tensor, damping: float, steps: int) -> dict[str, torch.Tensor]:
    """The trivial paths [N,steps,6] from the last two observed positions [N,6]: staying put, constant
    velocity and damped constant velocity."""
    v = (last - before)[:, None]
    ahead = torch.arange(1, steps + 1, dtype=last.dtype)[:, None]
    return {"constant_position": last[:, None].expand(-1, steps, -1),
            "constant_velocity": last[:, None] + ahead * v,
            "damped_velocity": last[:, None] + damped_sum(damping, steps).to(last.dtype)[:, None] * v}


def uncertain_baselines(dm, damping: float, k: int, test=None) -> dict[str, float]:
    """Damped constant velocity made uncertain, fitted on the training users' windows only: with a Gaussian
    around its endpoint whose per-axis spread is its endpoint error's RMS there (NLL, coverage), and as K
    hypotheses that scale its displacement by K quantiles of the scale that would have been exact there
    (best-of-K, so best-of-K is never compared with one guess). `test`: baseline_paths of the test windows,
    where the caller has them."""
    fits = {}
    for part in ("train", "test"):
        true, g = test if part == "test" and test is not None else baseline_paths(dm, part, damping)
        last = g["constant_position"]
        fits[part] = true.numpy(), last.numpy(), (g["damped_velocity"] - last).numpy()
    true, last, move = fits["train"]
    resid = true[:, -1] - last[:, -1] - move[:, -1]
    sigma = np.sqrt((resid ** 2).mean(0)).clip(1e-3)  # [6] mm
    d, e = move[:, -1], true[:, -1] - last[:, -1]
    exact = (d * e).sum(1) / np.maximum((d * d).sum(1), 1e-9)  # the scale of the guess that hits the endpoint
    scales = np.quantile(exact, (np.arange(k) + 0.5) / k)
    true, last, move = fits["test"]
    n = len(true)
    paths = last[:, None] + scales[None, :, None, None] * move[:, None]
    ade, fde = forecasts.min_of_k(paths, true)
    args = (true[:, -1], (last + move)[:, None, -1], np.broadcast_to(sigma, (n, 1, 6)), np.zeros((n, 1)))
    return {f"baseline/damped_velocity_{k}/min_ade@{k}": float(ade.mean()),
            f"baseline/damped_velocity_{k}/min_fde@{k}": float(fde.mean()),
            "baseline/damped_velocity_gaussian/endpoint_nll": float(forecasts.endpoint_nll(*args).mean()),
            **{f"baseline/damped_velocity_gaussian/coverage@{round(100 * lv)}": c
               for lv, c in forecasts.coverage(*args).items()}}


def fit_damping(dm) -> float:
    """The damping of the damped constant-velocity guess with the lowest mean FDE on the training windows."""
    pos = torch.from_numpy(dm.seqs.pos).double()
    s, starts = dm.spec, dm.split.train
    last_i = s.last_observed(starts)
    true = pos[torch.from_numpy(last_i + s.pred)]
    last, v = pos[last_i], pos[last_i] - pos[last_i - 1]
    fde = [float(tooltip_distance(last + damped_sum(a, s.pred)[-1] * v, true).mean()) for a in DAMPING_GRID]
    return float(DAMPING_GRID[int(np.argmin(fde))])


def per_gesture(o: dict, dm, damping: float, names: list[str]) -> tuple[dict, object]:
    """Trajectory errors at the last predicted step, by the gesture performed then, beside the trivial
    baselines (the paper's planned ablation: which gestures are hard to forecast): MAE/RMSE of d and FDE."""
    held, true = torch.from_numpy(o["held"]).double(), torch.from_numpy(o["true"]).double()
    # the same windows' baselines at the last step: the window's last two observed positions
    pos = torch.from_numpy(dm.seqs.pos).double()
    last_i = torch.from_numpy(dm.seqs.offsets[o["trial"]] + o["t"] + dm.spec.obs - 1)
    trivial = trivial_guesses(held, held - (pos[last_i] - pos[last_i - 1]), damping, dm.spec.pred)
    guesses = {"model": torch.from_numpy(o["pred"]).double(), **{k: g[:, -1] for k, g in trivial.items()}}
    d = {k: (with_distance(g) - with_distance(true))[:, D_COLUMNS] for k, g in guesses.items()}
    fde = {k: tooltip_distance(g, true).mean(-1) for k, g in guesses.items()}
    metrics, rows = {}, []
    for g in np.unique(o["gesture"]):
        sel = torch.from_numpy(o["gesture"] == g)
        for name in guesses:
            prefix = f"test/by_gesture/G{g}/" if name == "model" else f"baseline/by_gesture/G{g}/{name}/"
            metrics[prefix + "mae_d"] = float(d[name][sel].abs().mean())
            metrics[prefix + "rmse_d"] = float(d[name][sel].pow(2).mean(0).sqrt().mean())
            metrics[prefix + "fde"] = float(fde[name][sel].mean())
        metrics[f"test/by_gesture/G{g}/windows"] = int(sel.sum())
        rows.append(int(g))
    bars = {name.replace("_", " "): [metrics[(f"test/by_gesture/G{g}/" if name == "model" else
                                              f"baseline/by_gesture/G{g}/{name}/") + "fde"] for g in rows]
            for name in guesses}
    fig = plots.per_gesture_errors(rows, bars, [metrics[f"test/by_gesture/G{g}/windows"] for g in rows], "FDE",
                                   "trajectory error at the last predicted step, by gesture performed", names)
    return metrics, fig
