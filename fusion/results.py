"""Estimated trajectories: per-epoch states with covariances, TUM export.

Covariances are in the estimators' common tangent order (GTSAM's): ``[omega (3), p (3)]``
for the pose (body-frame increments, ``Pose3``), then world velocity (3), then the bias in
``ConstantBias`` order ``[acc (3), gyro (3)]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lumenpose.sensors.frames import quat_wxyz, quat_wxyz_to_matrix


@dataclass
class EstimatedTrajectory:
    t_s: list[float] = field(default_factory=list)
    R: list[np.ndarray] = field(default_factory=list)  # world_R_body
    p_m: list[np.ndarray] = field(default_factory=list)
    v_m_s: list[np.ndarray] = field(default_factory=list)
    bias: list[np.ndarray] = field(default_factory=list)  # [acc, gyro]
    cov: list[np.ndarray] = field(default_factory=list)  # (15, 15) or (6, 6) pose only
    # per epoch, which readings (CCD units / PSD emitters) of its record passed the EKF's gate
    accepted: list[np.ndarray | None] = field(default_factory=list)

    def append(self, t, R, p, v, bias, cov, accepted=None) -> None:
        self.accepted.append(accepted)
        self.t_s.append(float(t))
        self.R.append(np.asarray(R))
        self.p_m.append(np.asarray(p))
        self.v_m_s.append(np.asarray(v))
        self.bias.append(np.asarray(bias))
        self.cov.append(np.asarray(cov))

    def truncate_after(self, t_s: float) -> None:
        """Drop epochs later than ``t_s`` (a late record is being re-fused)."""
        k = int(np.searchsorted(np.asarray(self.t_s), t_s, side="right"))
        for lst in (self.t_s, self.R, self.p_m, self.v_m_s, self.bias, self.cov, self.accepted):
            del lst[k:]

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def times(self) -> np.ndarray:
        return np.asarray(self.t_s)

    @property
    def positions(self) -> np.ndarray:
        return np.asarray(self.p_m).reshape(-1, 3)

    def pose_covariances(self) -> np.ndarray:
        return np.asarray([c[:6, :6] for c in self.cov]).reshape(-1, 6, 6)

    def to_tum(self, path: str | Path | None = None) -> str:
        """TUM format, one line per epoch: ``t tx ty tz qx qy qz qw`` (evo reads it)."""
        lines = []
        for t, R, p in zip(self.t_s, self.R, self.p_m, strict=True):
            w, x, y, z = quat_wxyz(R)
            lines.append(
                f"{t:.9f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {x:.9f} {y:.9f} {z:.9f} {w:.9f}"
            )
        text = "\n".join(lines) + "\n"
        if path is not None:
            Path(path).write_text(text)
        return text


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t (N,), p (N, 3), R (N, 3, 3))`` from a TUM file."""
    a = np.loadtxt(path, ndmin=2)
    R = np.array([quat_wxyz_to_matrix(q) for q in a[:, [7, 4, 5, 6]]]).reshape(-1, 3, 3)
    return a[:, 0], a[:, 1:4], R
