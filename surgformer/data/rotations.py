"""Rotation maths the readers share: quaternions (x, y, z, w order, as ROS and the dVRK write them) to and from
rotation matrices, Euler angles to matrices, the angle between rotations, and angular velocity from a sampled
rotation."""

from __future__ import annotations

import numpy as np


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions [n, 4] in (x, y, z, w) order (ROS, dVRK) -> rotation matrices [n, 3, 3]."""
    x, y, z, w = q.T
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                     2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                     2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], 1).reshape(-1, 3, 3)


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrices [n, 3, 3] -> unit quaternions [n, 4] (x, y, z, w), from the largest diagonal term."""
    r = np.asarray(r, float)
    diag = np.stack([r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]], 1)
    tr = diag[:, 0] + diag[:, 1] + diag[:, 2]
    out = np.zeros((len(r), 4))
    by_trace = tr > diag.max(1)
    m = r[by_trace]
    s = 2 * np.sqrt(1 + tr[by_trace])
    out[by_trace] = np.stack([(m[:, 2, 1] - m[:, 1, 2]) / s, (m[:, 0, 2] - m[:, 2, 0]) / s,
                              (m[:, 1, 0] - m[:, 0, 1]) / s, s / 4], 1)
    largest = np.argmax(diag, 1)
    for a in range(3):  # the rest: from the largest diagonal term, a
        rows = ~by_trace & (largest == a)
        b, c, m = (a + 1) % 3, (a + 2) % 3, r[rows]
        s = 2 * np.sqrt(1 + m[:, a, a] - m[:, b, b] - m[:, c, c])
        out[np.ix_(rows, [a, b, c, 3])] = np.stack([s / 4, (m[:, b, a] + m[:, a, b]) / s,
                                                    (m[:, c, a] + m[:, a, c]) / s, (m[:, c, b] - m[:, b, c]) / s], 1)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def angular_velocity(rot: np.ndarray, hz: float) -> np.ndarray:
    """Angular velocity (rad/s) from rotations [frames, 3, 3] sampled at `hz`, in the tool's own frame (the
    skew part of R^T dR/dt), as the synthetic data integrates it."""
    w = np.transpose(rot, (0, 2, 1)) @ np.gradient(rot, 1 / hz, axis=0)
    return 0.5 * np.stack([w[:, 2, 1] - w[:, 1, 2], w[:, 0, 2] - w[:, 2, 0], w[:, 1, 0] - w[:, 0, 1]], 1)


def _about(axis: str, a: np.ndarray) -> np.ndarray:
    """[n] angles (rad) -> [n, 3, 3] rotations about the x, y or z axis."""
    c, s, one, zero = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    rows = {"x": [one, zero, zero, zero, c, -s, zero, s, c], "y": [c, zero, s, zero, one, zero, -s, zero, c],
            "z": [c, -s, zero, s, c, zero, zero, zero, one]}[axis]
    return np.stack(rows, 1).reshape(-1, 3, 3)


def euler_to_matrix(angles: np.ndarray, order: str = "xyz", degrees: bool = True) -> np.ndarray:
    """Euler angles [n, 3] -> rotation matrices [n, 3, 3]. `order` names the three axes as scipy does: lowercase
    about the fixed axes (extrinsic; "xyz": about x, then the fixed y, then the fixed z: R = Rz Ry Rx),
    uppercase about the moving ones (intrinsic; "XYZ": R = Rx Ry Rz). A wrap of an angle (179 to -179 degrees)
    is no jump of the rotation."""
    a = np.radians(angles) if degrees else np.asarray(angles, float)
    r = [_about(ax.lower(), a[:, i]) for i, ax in enumerate(order)]
    return r[2] @ r[1] @ r[0] if order.islower() else r[0] @ r[1] @ r[2]


def turn_angles(r: np.ndarray) -> np.ndarray:
    """Rotations [n, 3, 3] -> [n - 1] the angle (rad) each one turns to the next."""
    cos = (np.einsum("nij,nij->n", r[:-1], r[1:]) - 1) / 2  # trace(R_i^T R_{i+1})
    return np.arccos(np.clip(cos, -1.0, 1.0))
