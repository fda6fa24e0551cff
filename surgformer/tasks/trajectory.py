"""Trajectory prediction: where both tooltips are over the next T_pred samples, in mm."""

from __future__ import annotations

import numpy as np
import torch
from torchmetrics import MeanMetric
from torchmetrics.regression import MeanAbsoluteError, MeanSquaredError

from surgformer import plots, segmental
from surgformer.data.jigsaws import feature_columns
from surgformer.metrics import AXES, D_COLUMNS, tooltip_distance, trajectory_errors, with_distance
from surgformer.tasks.base import TaskModule
from surgformer.tasks.prediction import futures, pad

DAMPING_GRID = np.round(np.arange(0.0, 1.0001, 0.05), 2)


def damped_sum(alpha: float | torch.Tensor, steps: int) -> torch.Tensor:
    """[steps]: sum_{i=1..j} alpha^i for j = 1..steps, the multiples of the last velocity a damped
    constant-velocity guess moves by (alpha 1: constant velocity; 0: constant position)."""
    a = torch.as_tensor(alpha, dtype=torch.float64)
    return torch.cumsum(a ** torch.arange(1, steps + 1, dtype=torch.float64), 0)


class TrajectoryPrediction(TaskModule):
    """Window models: [K, onehot G][t+1..t+T_obs] and [P[t+1..t+T_obs], onehot G[t+T_obs+1..]] ->
    P[t+T_obs+1..t+T_obs+T_pred] (the paper). Whole-trial models (causal): at every frame t, from the trial so
    far and the future gestures, the displacement over the next T_pred samples. The future gestures are ground
    truth here (the paper's row); the cascade feeds the gesture predictor's estimates.

    Beyond the paper (task.options): `relative` makes every position input relative (window: to the last
    observed position, in the encoder's kinematics too; whole trial: per-frame displacements), so where a
    surgeon works does not matter; `residual` predicts the displacement from the last observed position;
    `damped` adds it to a damped constant-velocity guess (damping fitted on the training users). L2 loss
    summed over T_pred; metrics in mm: the paper's per axis and d at the last step, FDE and ADE."""

    NAME = "traj_pred"
    STREAM_INPUTS = ("gesture", "future")

    def __init__(self, residual: bool = False, relative: bool = False, damped: bool = False, **kw):
        super().__init__(residual=residual, relative=relative, damped=damped, **kw)
        self.residual, self.relative, self.damped = residual or relative or damped, relative, damped
        self.register_buffer("damping", torch.tensor(0.0))
        kinds = feature_columns(self.hparams.arm, self.hparams.get("features", "group"))
        self.register_buffer("pos_feats", torch.tensor([i for i, (_, f, _) in enumerate(kinds) if f == "pos"]),
                             persistent=False)

    def dims(self):
        return self.n_feat + self.n_classes, 6 + self.n_classes, 6

    def trial_dims(self):
        P, C = self.spec.pred, self.n_classes
        return self.n_feat + 6 + C + P * C, P * 6

    def headline(self):
        base = [f"baseline/{b}/{m}" for b in ("constant_position", "constant_velocity", "damped_velocity")
                for m in ("fde", "mae_d")]
        return ["test/fde", "test/ade", "test/mae_d", "test/mae_d1", "test/mae_d2", "test/rmse_d1", "test/rmse_d2",
                *base]

    def fit_to(self, dm):
        super().fit_to(dm)
        self.damping.fill_(fit_damping(dm))

    def to_mm(self, p: torch.Tensor) -> torch.Tensor:
        return p * self.pos_std + self.pos_mean

    def guess(self, last: torch.Tensor, before: torch.Tensor) -> torch.Tensor:
        """[...,6] x2 -> [...,T_pred,6]: the damped constant-velocity guess of the displacement (0 unless damped)."""
        if not self.damped:
            return torch.zeros(*last.shape[:-1], self.spec.pred, 6, device=last.device)
        mult = damped_sum(self.damping, self.spec.pred).to(last)
        return (last - before)[..., None, :] * mult[:, None]

    # -- window models
    def forward_batch(self, batch):
        k, p_obs, last = batch["k"], batch["p_obs"], batch["p_obs"][:, -1:]
        if self.relative:  # positions relative to the last observed one, everywhere
            k = k.clone()
            k[..., self.pos_feats] = k[..., self.pos_feats] - k[:, -1:, self.pos_feats]
            p_obs = p_obs - last
        src = torch.cat([k, self.onehot(batch["g_obs"])], -1)
        tgt = torch.cat([p_obs, self.onehot(batch["g_fut"])], -1)
        out = self.net(src, tgt)
        # residual: predict the displacement from the last observed position rather than where the tooltip is
        if self.residual:
            out = out + last + self.guess(batch["p_obs"][:, -1], batch["p_obs"][:, -2])
        return out

    def loss(self, batch):
        if self.whole_trial:
            return self.trial_loss(batch)
        return ((self.forward_batch(batch) - batch["p_fut"]) ** 2).sum((1, 2)).mean()

    def make_metrics(self):
        if self.whole_trial:
            return {}
        return {"rmse": MeanSquaredError(squared=False, num_outputs=8), "mae": MeanAbsoluteError(num_outputs=8),
                "fde": MeanMetric(), "ade": MeanMetric()}

    def evaluate(self, batch, stage, batch_idx):
        if self.whole_trial:
            return self.trial_evaluate(batch, stage)
        out = self.forward_batch(batch)
        path, true_path = self.to_mm(out), self.to_mm(batch["p_fut"])
        pred, true = path[:, -1], true_path[:, -1]
        m = self.metrics[stage]
        for name in ("rmse", "mae"):
            m[name].update(with_distance(pred), with_distance(true))
        dist = tooltip_distance(path, true_path)
        m["fde"].update(dist[:, -1].mean(-1))
        m["ade"].update(dist.mean((1, 2)))
        self.keep(stage, batch, pred=pred, true=true, gesture=batch["g_fut"][:, -1],
                  held=self.to_mm(batch["p_obs"][:, -1]))  # the last observed position: constant-position guess
        return ((out - batch["p_fut"]) ** 2).sum((1, 2)).mean()

    def compute_metrics(self, stage):
        if self.whole_trial:
            kept = getattr(self, f"{stage}_paths", [])
            if not kept:
                return {}
            pred, true = (torch.cat([k[i] for k in kept]) for i in (0, 1))
            return trajectory_errors(pred, true, f"{stage}/")
        out = {}
        for name in ("rmse", "mae"):
            values = self.metrics[stage][name].compute()
            out.update({f"{stage}/{name}_{a}": float(v) for a, v in zip(AXES, values)})
            out[f"{stage}/{name}_d"] = float(values[D_COLUMNS].mean())
        for name in ("fde", "ade"):
            out[f"{stage}/{name}"] = float(self.metrics[stage][name].compute())
        return out

    # -- whole-trial models
    def trial_inputs(self, batch, g_fut=None) -> torch.Tensor:
        """[B,T,d_in]: kinematics (positions as per-frame displacements when relative), tooltip positions (the
        same), the current gesture and the next T_pred gestures (ground truth unless g_fut [B,T,T_pred])."""
        k, p, g = batch["k"], batch["p"], batch["g"]
        if self.relative:
            k = k.clone()
            k[..., self.pos_feats] = diff(k[..., self.pos_feats]) * self.hz
            p = diff(p) * self.hz
        g_fut = futures(g, self.spec.pred) if g_fut is None else g_fut
        return torch.cat([k, p, self.onehot(g), self.onehot(g_fut).flatten(2)], -1)

    def trial_paths(self, batch, g_fut=None) -> list[torch.Tensor]:
        """Predicted positions [B,T,T_pred,6] (normalised) of every stage."""
        p = batch["p"]
        before = torch.cat([p[:, :1], p[:, :-1]], 1)
        base = p[:, :, None] + self.guess(p, before)
        return [base + y.unflatten(-1, (self.spec.pred, 6)) for y in self.net(self.trial_inputs(batch, g_fut),
                                                                              batch["mask"])]

    def trial_loss(self, batch, paths=None):
        paths = paths if paths is not None else self.trial_paths(batch)
        target = futures(batch["p"], self.spec.pred)
        T = batch["p"].shape[1]
        ok = torch.arange(T, device=target.device)[None] + self.spec.pred < batch["length"][:, None]
        return sum(((y - target) ** 2).sum((2, 3))[ok].mean() for y in paths)

    def on_validation_epoch_start(self):
        self.val_paths = []

    def on_test_epoch_start(self):
        super().on_test_epoch_start()
        self.test_paths = []

    def trial_evaluate(self, batch, stage):
        paths = self.trial_paths(batch)
        target = futures(batch["p"], self.spec.pred)
        kept = self.val_paths if stage == "val" else self.test_paths
        for j, n in enumerate(batch["length"].tolist()):
            t = self.trial_windows(n)
            kept.append((self.to_mm(paths[-1][j, t]).detach().cpu(), self.to_mm(target[j, t]).cpu()))
        if stage == "test":
            g_last = futures(batch["g"], self.spec.pred)[..., -1]
            self.keep_trials(stage, batch, path=self.to_mm(paths[-1]), true=self.to_mm(target), gesture=g_last,
                             held=self.to_mm(batch["p"]))
        return self.trial_loss(batch, paths)

    # -- the cascade
    @torch.no_grad()
    def paths(self, dm, current: dict[int, np.ndarray] | None = None,
              future: dict[int, np.ndarray] | None = None) -> dict[int, np.ndarray]:
        """Each test trial's predicted path [n, T_pred, 6] in mm at every sample that ends a window (NaN
        elsewhere), fed the ground truth (None) or the estimates: `current` labels per trial and `future`, the
        forecast [n, T_pred] made at each sample (GesturePrediction.forecast); windows lacking one get none."""
        P, obs = self.spec.pred, self.spec.obs
        out = {i: np.full((int(dm.seqs.offsets[i + 1] - dm.seqs.offsets[i]), P, 6), np.nan)
               for i in dm.trial_split.test}
        for batch in dm.test_dataloader():
            if not self.whole_trial:
                rows = list(zip(batch["trial"].tolist(), batch["t"].tolist()))
                g_obs, g_fut = batch["g_obs"], batch["g_fut"]
                if current is not None:
                    g_obs = torch.stack([torch.from_numpy(current[tr][t: t + obs]) for tr, t in rows])
                    g_fut = torch.stack([torch.from_numpy(future[tr][t + obs - 1]) for tr, t in rows])
                ok = ((g_obs >= 0).all(1) & (g_fut >= 0).all(1)).tolist()
                mm = self.to_mm(self.forward_batch(dict(batch, g_obs=g_obs.clamp(min=0), g_fut=g_fut.clamp(min=0))))
                for j, (tr, t) in enumerate(rows):
                    if ok[j]:
                        out[tr][t + obs - 1] = mm[j].numpy()
                continue
            g, g_fut = batch["g"], None
            if current is not None:
                g = pad([current[int(tr)] for tr in batch["trial"]], segmental.NONE)
                g_fut = torch.nn.utils.rnn.pad_sequence([torch.from_numpy(future[int(tr)]) for tr in batch["trial"]],
                                                        batch_first=True, padding_value=segmental.NONE)
            mm = self.to_mm(self.trial_paths(dict(batch, g=g.clamp(min=0)), None if g_fut is None else
                                             g_fut.clamp(min=0))[-1]).numpy()
            for j, (tr, n) in enumerate(zip(batch["trial"].tolist(), batch["length"].tolist())):
                t = self.trial_windows(n)
                if g_fut is not None:
                    known = np.convolve((g[j, :n] >= 0).numpy(), np.ones(obs), "full")[:n] == obs
                    t = t[known[t] & (g_fut[j, t] >= 0).all(-1).numpy()]
                out[tr][t] = mm[j, t]
        return out

    # -- analysis
    def window_outputs(self) -> dict[str, np.ndarray]:
        """The last predicted step of every test window: trial, t (the window's first observed sample), pred,
        true, gesture (performed then), held (the last observed position); whole-trial models on the same windows."""
        o = self.test_outputs()
        if not self.whole_trial:
            return o
        rows = {"trial": [], "t": [], "pred": [], "true": [], "gesture": [], "held": []}
        for i, v in sorted(o.items()):
            t = self.trial_windows(len(v["path"]))
            rows["trial"].append(np.full(len(t), i))
            rows["t"].append(t - self.spec.obs + 1)  # the window's first observed sample
            rows["pred"].append(v["path"][t, -1])
            rows["true"].append(v["true"][t, -1])
            rows["gesture"].append(v["gesture"][t])
            rows["held"].append(v["held"][t])
        return {k: np.concatenate(v) for k, v in rows.items()}

    def analyse(self, dm, out):
        o = self.window_outputs()
        metrics, fig = per_gesture(o, dm, float(self.damping))
        figures = {f"test/{self.NAME}_errors_by_gesture": fig}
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
        out = {}
        for name, path in guesses.items():
            out.update(trajectory_errors(path, true, f"baseline/{name}/"))
        return out

    # -- export and streaming
    def export_inputs(self, batch=2):
        s, c = self.spec, self.n_classes
        k = torch.randn(batch, s.obs, self.n_feat)
        if self.whole_trial:
            return (k, torch.randint(0, c, (batch, s.obs)), torch.randn(batch, s.obs, 6),
                    torch.ones(batch, s.obs, dtype=torch.bool))
        return (k, torch.randint(0, c, (batch, s.obs)), torch.randn(batch, s.obs, 6),
                torch.randint(0, c, (batch, s.pred)))

    def export_forward(self, k, g, p, last):
        """Window models: (k [B,T,F], g_obs [B,T], p_obs [B,T,6], g_fut [B,T_pred]) -> future positions in mm
        [B,T_pred,6]. Whole-trial models: (k, g [B,T], p [B,T,6], mask [B,T]) -> [B,T,T_pred,6] mm, each frame's
        forecast (the future gestures taken from g)."""
        if self.whole_trial:
            return self.to_mm(self.trial_paths({"k": k, "g": g, "p": p, "mask": last})[-1])
        return self.to_mm(self.forward_batch({"k": k, "g_obs": g, "p_obs": p, "g_fut": last}))

    def stream_window(self, net, k, context):
        fut = torch.as_tensor(np.asarray(context["future"], dtype=np.int64))[None]
        if fut.shape != (1, self.spec.pred):
            raise ValueError(f"traj_pred needs {self.spec.pred} future gestures, got {tuple(fut.shape[1:])}")
        return {"future_positions_mm": net(k, context["g"], context["p"], fut)[0].numpy()}

    def stream_frame_input(self, state, k, p, gesture=None, future=None):
        fut = torch.as_tensor(np.asarray(future, dtype=np.int64))
        if fut.shape != (self.spec.pred,):
            raise ValueError(f"traj_pred needs {self.spec.pred} future gestures, got {tuple(fut.shape)}")
        prev_k, prev_p = state.get("k", k), state.get("p", p)
        state["k"], state["p"], state["before"] = k, p, prev_p
        if self.relative:
            k = k.clone()
            k[self.pos_feats] = (k[self.pos_feats] - prev_k[self.pos_feats]) * self.hz
            dp = (p - prev_p) * self.hz
        else:
            dp = p
        return torch.cat([k, dp, self.eye[int(gesture)], self.eye[fut].flatten()])[None]

    def stream_output(self, y, state):
        p = state["p"]
        path = p + self.guess(p, state["before"]) + y[0].unflatten(-1, (self.spec.pred, 6))
        return {"future_positions_mm": self.to_mm(path).numpy()}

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
    last_i = starts + s.past + s.obs - 1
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


def fit_damping(dm) -> float:
    """The damping of the damped constant-velocity guess with the lowest mean FDE on the training windows."""
    pos = torch.from_numpy(dm.seqs.pos).double()
    s, starts = dm.spec, dm.split.train
    last_i = starts + s.past + s.obs - 1
    true = pos[torch.from_numpy(last_i + s.pred)]
    last, v = pos[last_i], pos[last_i] - pos[last_i - 1]
    fde = [float(tooltip_distance(last + damped_sum(a, s.pred)[-1] * v, true).mean()) for a in DAMPING_GRID]
    return float(DAMPING_GRID[int(np.argmin(fde))])


def per_gesture(o: dict, dm, damping: float) -> tuple[dict, object]:
    """Trajectory errors at the last predicted step, by the gesture performed then, beside the trivial
    baselines (the paper's planned ablation: which gestures are hard to forecast): MAE/RMSE of d and FDE."""
    held, true = torch.from_numpy(o["held"]).double(), torch.from_numpy(o["true"]).double()
    # the same windows' baselines at the last step: the window's last two observed positions
    pos = torch.from_numpy(dm.seqs.pos).double()
    last_i = torch.from_numpy(dm.seqs.offsets[o["trial"]] + o["t"] + dm.spec.obs - 1)
    v = pos[last_i] - pos[last_i - 1]
    guesses = {"model": torch.from_numpy(o["pred"]).double(), "constant_position": held,
               "constant_velocity": held + dm.spec.pred * v,
               "damped_velocity": held + float(damped_sum(damping, dm.spec.pred)[-1]) * v}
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
                                   "trajectory error at the last predicted step, by gesture performed")
    return metrics, fig
