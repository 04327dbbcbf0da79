"""The swarm's reference: a virtual structure of one centre trajectory and constant
offsets (Remark 2.1.2), with a common yaw reference. Pure math: no I/O."""

from __future__ import annotations

import numpy as np

from ground.scenario.trajectories import Piecewise, Trajectory
from ground.scenario.yaw import YawTrajectory


class SwarmReference:
    """Virtual structure (Remark 2.1.2): eta_id(t) = eta_od(t) + l_i, psi_id(t) = psi_d(t).

    Constant offsets make (8)'s second line hold by construction; (8)'s first line needs
    distinct offsets (checked by ``ground.scenario.checks.check_scenario``).
    """

    def __init__(
        self,
        centre: Piecewise | Trajectory,
        offsets_m: np.ndarray,
        yaw: YawTrajectory,
    ) -> None:
        off = np.array(offsets_m, dtype=float)
        if off.ndim != 2 or off.shape[1] != 3 or off.shape[0] < 1:
            raise ValueError(f"offsets_m must have shape (N, 3), got {off.shape}")
        if not np.all(np.isfinite(off)):
            raise ValueError("offsets_m must be finite")
        self.centre = centre
        self.offsets_m = off
        self.yaw = yaw
        self.n_aircraft: int = off.shape[0]

    @property
    def breakpoints(self) -> tuple[float, ...]:
        return tuple(self.centre.breakpoints)

    def piece_at(self, t: float) -> Trajectory:
        """The centre piece valid at ``t`` (right-continuous)."""
        return self.centre.piece_at(t)

    def intervals(self, t0: float, t1: float) -> list[tuple[float, float, Trajectory]]:
        """The centre's ``intervals``."""
        return self.centre.intervals(t0, t1)

    def eta_d(self, t: float, piece: Trajectory | None = None) -> np.ndarray:
        """(N, 5, 3): eta_id and its derivatives 1..4 (from ``piece`` if given)."""
        c = (piece if piece is not None else self.centre).derivatives(t)
        out = np.repeat(c[None, :, :], self.n_aircraft, axis=0)
        out[:, 0, :] += self.offsets_m
        return out

    def psi_d(self, t: float) -> np.ndarray:
        """(N, 3): psi_d, psidot_d, psiddot_d, the same for every aircraft."""
        return np.tile(self.yaw.derivatives(t), (self.n_aircraft, 1))

    def __repr__(self) -> str:
        return (
            f"SwarmReference(centre={self.centre!r}, offsets_m={self.offsets_m.tolist()}, "
            f"yaw={self.yaw!r})"
        )
