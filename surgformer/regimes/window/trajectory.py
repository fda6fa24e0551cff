"""Trajectory prediction with a window model: the paper's one-pass decoder, export and the stream step (the
task's own parts: surgformer/tasks/trajectory.py)."""

from __future__ import annotations

import numpy as np
import torch
from torchmetrics import MeanMetric
from torchmetrics.regression import MeanAbsoluteError, MeanSquaredError

from surgformer.errors import ConfigError
from surgformer.metrics import AXES, D_COLUMNS, tooltip_distance, with_distance
from surgformer.regimes.window import WindowRegime
from surgformer.tasks.trajectory import TrajectoryPrediction


class WindowTrajectory(WindowRegime, TrajectoryPrediction):
    """[K, onehot G][t+1..t+T_obs] and [P[t+1..t+T_obs], onehot G[t+T_obs+1..]] -> P[t+T_obs+1..t+T_obs+T_pred]
    (the paper). `relative`: positions relative to the last observed one, in the encoder's kinematics too."""

    @classmethod
    def resolve(cls, options, ensemble):
        if options.modes != 1:
            raise ConfigError("task.options.modes > 1 (several hypotheses of the path) needs a whole-trial model "
                              "(model=mstcn, ...): the paper's window Transformer decodes one path")
        return options

    def check_test_option(self, key, value):
        if key in ("correction_scale", "point", "hypotheses"):
            raise ConfigError(f"{key} changes the whole-trial trajectory models, not a window model")

    @classmethod
    def dims(cls, shape):
        return shape.n_feat + shape.n_classes, 6 + shape.n_classes, 6

    def make_metrics(self):
        return {"rmse": MeanSquaredError(squared=False, num_outputs=8), "mae": MeanAbsoluteError(num_outputs=8),
                "fde": MeanMetric(), "ade": MeanMetric()}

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
        return ((self.forward_batch(batch) - batch["p_fut"]) ** 2).sum((1, 2)).mean()

    def evaluate(self, batch, stage, batch_idx):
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
        out = {}
        for name in ("rmse", "mae"):
            values = self.metrics[stage][name].compute()
            out.update({f"{stage}/{name}_{a}": float(v) for a, v in zip(AXES, values)})
            out[f"{stage}/{name}_d"] = float(values[D_COLUMNS].mean())
        for name in ("fde", "ade"):
            out[f"{stage}/{name}"] = float(self.metrics[stage][name].compute())
        return out

    def window_outputs(self):
        return self.test_outputs()

    @torch.no_grad()
    def paths(self, dm, current: dict[int, np.ndarray] | None = None,
              future: dict[int, np.ndarray] | None = None) -> tuple[dict[int, np.ndarray], dict[int, tuple]]:
        """TrajectoryPrediction.paths, from this regime's batches (one path: no mixtures)."""
        obs, out = self.spec.obs, self.no_paths(dm)
        for batch in dm.test_dataloader():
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
        return out, {}

    def export_inputs(self, batch=2):
        s, c = self.spec, self.n_classes
        return (torch.randn(batch, s.obs, self.n_feat), torch.randint(0, c, (batch, s.obs)),
                torch.randn(batch, s.obs, 6), torch.randint(0, c, (batch, s.pred)))

    def export_forward(self, k, g, p, g_fut):
        """(k [B,T,F], g_obs [B,T], p_obs [B,T,6], g_fut [B,T_pred]) -> future positions in mm [B,T_pred,6]."""
        return self.to_mm(self.forward_batch({"k": k, "g_obs": g, "p_obs": p, "g_fut": g_fut}))

    def stream_window(self, net, k, context):
        fut = torch.as_tensor(np.asarray(context["future"], dtype=np.int64))[None]
        if fut.shape != (1, self.spec.pred):
            raise ValueError(f"traj_pred needs {self.spec.pred} future gestures, got {tuple(fut.shape[1:])}")
        return {"future_positions_mm": net(k, context["g"], context["p"], fut)[0].numpy()}
