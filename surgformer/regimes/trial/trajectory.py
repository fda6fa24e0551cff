"""Trajectory prediction with a whole-trial model: K-mode paths and their loss, the cascade's paths, export and
the stream step (the task's own parts: surgformer/tasks/trajectory.py)."""

from __future__ import annotations

import math

import numpy as np
import torch

from surgformer import segmental
from surgformer.metrics import trajectory_errors
from surgformer.models.ensemble import mean_output
from surgformer.regimes.trial import TrialRegime, pad
from surgformer.tasks.prediction import futures
from surgformer.tasks.trajectory import TrajectoryPrediction, diff


class TrialTrajectory(TrialRegime, TrajectoryPrediction):
    """At every frame t, from the trial so far and the future gestures, the displacement over the next T_pred
    samples. `relative`: positions (in the kinematics too) as per-frame displacements. `correction_scale` (test
    time): the learnt correction to the guess (damped constant velocity) times s, 1 the model's own, 0 the guess:
    shrinking toward the baseline, s chosen on the validation trials (surgformer.evaluate ... --split val).
    `point` (K modes; a test-time option too): the point forecast is the most likely mode's path (`mode`) or the
    mixture's mean (`mean`, the modes weighted: the path of least expected squared error under the mixture).
    `hypotheses` (K modes; test time too): which K paths best-of-K scores and the stream gives
    (TrajectoryPrediction.best_of_k: K covering the mixture, or its K most likely modes)."""

    @classmethod
    def trial_dims(cls, shape):
        P, C, K = shape.spec.pred, shape.n_classes, shape.options.modes
        return shape.n_feat + 6 + C + P * C, P * 6 if K == 1 else K * (P * 6 + 1 + P)

    @property
    def mode_width(self) -> int:
        return self.spec.pred * 6 + 1 + self.spec.pred  # one mode's output: its path, weight and spread per step

    def split_modes(self, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """A K-mode output [..., K x mode_width] -> its paths [..., K*P*6], weight logits [..., K] and log spreads
        [..., K*P], flat as laid out; K read from the width (the model's K, or an ensemble's M x K)."""
        P = self.spec.pred
        K = y.shape[-1] // self.mode_width
        return y[..., :K * P * 6], y[..., K * P * 6:K * P * 6 + K], y[..., K * P * 6 + K:]

    def combine_members(self, outs):
        """One path each: the members' paths averaged. K modes each: the average of M mixtures is one mixture of
        their M x K modes, each weight divided by M (a deep ensemble's predictive distribution), laid out as one
        member's output with M x K modes."""
        if self.modes == 1:
            return mean_output(outs)
        parts = [self.split_modes(y) for y in outs]
        weights = [w.log_softmax(-1) - math.log(len(outs)) for _, w, _ in parts]
        return torch.cat([*(p[0] for p in parts), *weights, *(p[2] for p in parts)], -1)

    def make_metrics(self):
        return {}

    def read_modes(self, y: torch.Tensor, base: torch.Tensor):
        """The net's output [..., d_out] and the guess [..., T_pred, 6] -> paths [..., K, T_pred, 6] (normalised),
        log weights [..., K] and log spreads [..., K, T_pred] (None for one path: K = 1 is today's model)."""
        P, s = self.spec.pred, 1.0 if self.training else self.options.correction_scale
        if self.modes == 1:
            return (base + s * y.unflatten(-1, (P, 6)))[..., None, :, :], torch.zeros_like(y[..., :1]), None
        mu, logits, log_sigma = self.split_modes(y)
        K = logits.shape[-1]
        mu = s * mu.unflatten(-1, (K, P, 6))
        logw = logits.log_softmax(-1)
        log_sigma = log_sigma.unflatten(-1, (K, P)).clamp(-6.0, 3.0)
        return base[..., None, :, :] + mu, logw, log_sigma

    @staticmethod
    def most_likely(paths: torch.Tensor, logw: torch.Tensor) -> torch.Tensor:
        """[..., K, P, 6], [..., K] -> [..., P, 6]: the point forecast, the most likely mode's path."""
        idx = logw.argmax(-1)[..., None, None, None].expand(*paths.shape[:-3], 1, *paths.shape[-2:])
        return paths.gather(-3, idx)[..., 0, :, :]

    def point_path(self, paths: torch.Tensor, logw: torch.Tensor) -> torch.Tensor:
        """[..., K, P, 6], [..., K] -> [..., P, 6]: the point forecast `point` asks for (K = 1: the one path)."""
        if self.options.point == "mean":
            return (logw.exp()[..., None, None] * paths).sum(-3)
        return self.most_likely(paths, logw)

    def compute_metrics(self, stage):
        kept = getattr(self, f"{stage}_paths", [])
        if not kept:
            return {}
        pred, true = (torch.cat([k[i] for k in kept]) for i in (0, 1))
        return trajectory_errors(pred, true, f"{stage}/")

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

    def trial_modes(self, batch, g_fut=None) -> list[tuple]:
        """Every stage's (paths [B,T,K,T_pred,6] normalised, log weights [B,T,K], log spreads or None)."""
        p = batch["p"]
        before = torch.cat([p[:, :1], p[:, :-1]], 1)
        base = p[:, :, None] + self.guess(p, before)
        return [self.read_modes(y, base) for y in self.net(self.trial_inputs(batch, g_fut), batch["mask"])]

    def trial_paths(self, batch, g_fut=None) -> list[torch.Tensor]:
        """Predicted positions [B,T,T_pred,6] (normalised) of every stage: the point forecast."""
        return [self.point_path(paths, logw) for paths, logw, _ in self.trial_modes(batch, g_fut)]

    def loss(self, batch, modes=None):
        """One path: L2 summed over T_pred (the paper's). K modes: the negative log-likelihood of the true path
        under the mixture (isotropic Gaussians per step, in normalised units)."""
        modes = modes if modes is not None else self.trial_modes(batch)
        target = futures(batch["p"], self.spec.pred)
        T = batch["p"].shape[1]
        ok = torch.arange(T, device=target.device)[None] + self.spec.pred < batch["length"][:, None]
        total = 0.0
        for paths, logw, log_sigma in modes:
            if log_sigma is None:
                total = total + ((paths[..., 0, :, :] - target) ** 2).sum((2, 3))[ok].mean()
                continue
            d2 = ((paths - target[..., None, :, :]) ** 2).sum(-1)  # [B,T,K,P]
            log_n = (-0.5 * d2 * torch.exp(-2 * log_sigma) - 6 * log_sigma).sum(-1)  # constants dropped
            total = total - torch.logsumexp(logw + log_n, -1)[ok].mean()
        return total

    def on_validation_epoch_start(self):
        self.val_paths = []

    def on_test_epoch_start(self):
        super().on_test_epoch_start()
        self.test_paths = []

    def evaluate(self, batch, stage, batch_idx):
        modes = self.trial_modes(batch)
        paths_k, logw, log_sigma = modes[-1]
        point = self.point_path(paths_k, logw)
        target = futures(batch["p"], self.spec.pred)
        kept = self.val_paths if stage == "val" else self.test_paths
        for j, n in enumerate(batch["length"].tolist()):
            t = self.trial_windows(n)
            kept.append((self.to_mm(point[j, t]).detach().cpu(), self.to_mm(target[j, t]).cpu()))
        if stage == "test":
            g_last = futures(batch["g"], self.spec.pred)[..., -1]
            extra = {} if log_sigma is None else {  # the mixture at the horizon, in mm (spread per axis)
                "modes": self.to_mm(paths_k), "logw": logw,
                "sigma": torch.exp(log_sigma[..., -1:]) * self.pos_std}
            self.keep_trials(stage, batch, path=self.to_mm(point), true=self.to_mm(target), gesture=g_last,
                             held=self.to_mm(batch["p"]), **extra)
        return self.loss(batch, modes)

    def window_outputs(self) -> dict[str, np.ndarray]:
        rows = {"trial": [], "t": [], "pred": [], "true": [], "gesture": [], "held": [], "true_path": []}
        for i, v in sorted(self.test_outputs().items()):
            t = self.trial_windows(len(v["path"]))
            rows["trial"].append(np.full(len(t), i))
            rows["t"].append(t - self.spec.obs + 1)  # the window's first observed sample
            rows["pred"].append(v["path"][t, -1])
            rows["true"].append(v["true"][t, -1])
            rows["gesture"].append(v["gesture"][t])
            rows["held"].append(v["held"][t])
            rows["true_path"].append(v["true"][t])
            for k in ("modes", "logw", "sigma"):
                if k in v:
                    rows.setdefault(k, []).append(v[k][t])
        return {k: np.concatenate(v) for k, v in rows.items()}

    @torch.no_grad()
    def paths(self, dm, current: dict[int, np.ndarray] | None = None,
              future: dict[int, np.ndarray] | None = None) -> tuple[dict[int, np.ndarray], dict[int, tuple]]:
        """TrajectoryPrediction.paths, from this regime's batches."""
        out, mixtures = self.no_paths(dm), {}
        for batch in dm.test_dataloader():
            g, g_fut = batch["g"], None
            if current is not None:
                g = pad([current[int(tr)] for tr in batch["trial"]], segmental.NONE)
                g_fut = torch.nn.utils.rnn.pad_sequence([torch.from_numpy(future[int(tr)]) for tr in batch["trial"]],
                                                        batch_first=True, padding_value=segmental.NONE)
            paths_k, logw, log_sigma = self.trial_modes(dict(batch, g=g.clamp(min=0)), None if g_fut is None else
                                                        g_fut.clamp(min=0))[-1]
            mm = self.to_mm(self.point_path(paths_k, logw)).numpy()
            for j, (tr, n) in enumerate(zip(batch["trial"].tolist(), batch["length"].tolist())):
                t = self.trial_windows(n)
                if g_fut is not None:
                    known = self.spec.fully_known((g[j, :n] >= 0).numpy())
                    t = t[known[t] & (g_fut[j, t] >= 0).all(-1).numpy()]
                out[tr][t] = mm[j, t]
                if log_sigma is not None:
                    mixtures[tr] = t, (self.to_mm(paths_k[j, t]).numpy(), logw[j, t].numpy(),
                                       (torch.exp(log_sigma[j, t][..., -1:]) * self.pos_std).numpy())
        return out, mixtures

    def export_inputs(self, batch=2):
        s, c = self.spec, self.n_classes
        return (torch.randn(batch, s.obs, self.n_feat), torch.randint(0, c, (batch, s.obs)),
                torch.randn(batch, s.obs, 6), torch.ones(batch, s.obs, dtype=torch.bool))

    def export_forward(self, k, g, p, mask):
        """(k, g [B,T], p [B,T,6], mask [B,T]) -> [B,T,T_pred,6] mm, each frame's forecast (the future gestures
        taken from g)."""
        return self.to_mm(self.trial_paths({"k": k, "g": g, "p": p, "mask": mask})[-1])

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
        """The point forecast in mm (`point`); with K modes also every mode's path, weight and spread per step and axis
        (mm, one standard deviation of its isotropic Gaussian in normalised units), and with `hypotheses=cover` the K
        paths that cover the mixture and their weights."""
        p = state["p"]
        paths, logw, log_sigma = self.read_modes(y[0], p + self.guess(p, state["before"]))
        out = {"future_positions_mm": self.to_mm(self.point_path(paths, logw)).numpy()}
        if log_sigma is not None:
            out |= {"modes_mm": self.to_mm(paths).numpy(), "mode_weights": logw.exp().numpy(),
                    "mode_sigma_mm": (torch.exp(log_sigma)[..., None] * self.pos_std).numpy()}
            if self.options.hypotheses == "cover":  # the K paths best-of-K scores, as the test chose them
                h, hw = self.best_of_k(out["modes_mm"][None], logw.numpy()[None], out["mode_sigma_mm"][None, :, -1])
                out |= {"hypotheses_mm": h[0], "hypothesis_weights": np.exp(hw[0])}
        return out
