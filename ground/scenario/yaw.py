"""Yaw references psi_d(t), twice differentiable (Assumption 2.1.2). Pure math: no I/O."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np


class YawTrajectory(ABC):
    """Reference yaw psi_d(t), twice differentiable (Assumption 2.1.2)."""

    @abstractmethod
    def derivatives(self, t: float) -> np.ndarray:
        """(3,): psi_d, psidot_d, psiddot_d at ``t`` (rad, rad/s, rad/s^2)."""


class ConstantYaw(YawTrajectory):
    """psi_d = value (Section V uses 0)."""

    def __init__(self, value_rad: float = 0.0) -> None:
        self.value_rad = float(value_rad)

    def derivatives(self, t: float) -> np.ndarray:
        return np.array([self.value_rad, 0.0, 0.0])

    def __repr__(self) -> str:
        return f"ConstantYaw(value_rad={self.value_rad})"


class LinearYaw(YawTrajectory):
    """psi_d = value + rate t."""

    def __init__(self, value_rad: float, rate_rad_s: float) -> None:
        self.value_rad = float(value_rad)
        self.rate_rad_s = float(rate_rad_s)

    def derivatives(self, t: float) -> np.ndarray:
        return np.array([self.value_rad + self.rate_rad_s * t, self.rate_rad_s, 0.0])

    def __repr__(self) -> str:
        return f"LinearYaw(value_rad={self.value_rad}, rate_rad_s={self.rate_rad_s})"


class SinusoidYaw(YawTrajectory):
    """psi_d = offset + amplitude sin(2 pi f t + phase)."""

    def __init__(
        self,
        amplitude_rad: float,
        frequency_hz: float,
        phase_rad: float = 0.0,
        offset_rad: float = 0.0,
    ) -> None:
        self.amplitude_rad = float(amplitude_rad)
        self.frequency_hz = float(frequency_hz)
        self.phase_rad = float(phase_rad)
        self.offset_rad = float(offset_rad)

    def derivatives(self, t: float) -> np.ndarray:
        w = 2.0 * math.pi * self.frequency_hz
        a = w * t + self.phase_rad
        A = self.amplitude_rad
        return np.array(
            [self.offset_rad + A * math.sin(a), A * w * math.cos(a), -A * w * w * math.sin(a)]
        )

    def __repr__(self) -> str:
        return (
            f"SinusoidYaw(amplitude_rad={self.amplitude_rad}, frequency_hz={self.frequency_hz}, "
            f"phase_rad={self.phase_rad}, offset_rad={self.offset_rad})"
        )
