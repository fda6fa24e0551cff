"""Trajectory errors, one home for every caller (the task's metrics, the baselines, the cascade, per-gesture
tables). Positions are [.., 6]: xyz of the left tooltip (arm 1), then of the right one (arm 2), in mm.

The paper's metrics: MAE / RMSE of x, y, z and of d = distance from the camera origin, per arm, at the last
predicted step. d hides direction (any point on the same sphere scores 0), so the path is also measured by the
Euclidean displacement error of each tooltip: FDE at the last step, ADE averaged over the predicted steps.
"""

from __future__ import annotations

import torch

AXES = [f"{a}{arm}" for arm in (1, 2) for a in ("x", "y", "z", "d")]  # arm 1 = left, 2 = right
D_COLUMNS = [3, 7]  # d1, d2 in with_distance's output


def with_distance(p: torch.Tensor) -> torch.Tensor:
    """[.., 6] xyz left/right -> [.., 8] x1 y1 z1 d1 x2 y2 z2 d2, d = distance from the camera origin."""
    left, right = p[..., :3], p[..., 3:]
    return torch.cat([left, left.norm(dim=-1, keepdim=True), right, right.norm(dim=-1, keepdim=True)], -1)


def tooltip_distance(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """[.., 6] -> [.., 2]: Euclidean distance between predicted and true position of each tooltip."""
    return (pred - true).unflatten(-1, (2, 3)).norm(dim=-1)


def trajectory_errors(pred: torch.Tensor, true: torch.Tensor, prefix: str) -> dict[str, float]:
    """Every trajectory metric of predicted paths pred/true [N, T_pred, 6] (mm), as {prefix + name: value}:
    the paper's mae_/rmse_ of each axis at the last step and mae_d / rmse_d (mean of both arms), fde1/fde2/fde
    (last step) and ade1/ade2/ade (all steps), in double precision."""
    pred, true = pred.double(), true.double()
    err = with_distance(pred[:, -1]) - with_distance(true[:, -1])
    out = {}
    for metric, values in (("rmse", err.pow(2).mean(0).sqrt()), ("mae", err.abs().mean(0))):
        out.update({f"{prefix}{metric}_{a}": float(v) for a, v in zip(AXES, values)})
        out[f"{prefix}{metric}_d"] = float(values[D_COLUMNS].mean())
    dist = tooltip_distance(pred, true)  # [N, T_pred, 2]
    for name, values in (("fde", dist[:, -1].mean(0)), ("ade", dist.mean((0, 1)))):
        out.update({f"{prefix}{name}{arm}": float(v) for arm, v in zip((1, 2), values)})
        out[f"{prefix}{name}"] = float(values.mean())
    return out
