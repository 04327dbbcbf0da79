"""The autopilot's gains vector ``G`` (float64[G_SIZE]) and its vehicle parameters.

Gains are vehicle parameters with PX4's names (``protocol.params.AUTOPILOT_PARAMS``);
``G`` holds them in SI units (rad, rad/s) at fixed offsets so that the compiled step takes
one array. The rate-loop gains act on angular acceleration (docs/autopilot.md).

Layout (offset: entries, unit):

- ``G_ATT_P`` (3): MC_ROLL_P, MC_PITCH_P, MC_YAW_P [1/s]
- ``G_YAW_WEIGHT`` (1): MC_YAW_WEIGHT
- ``G_RATE_P`` (3): MC_ROLLRATE_P, MC_PITCHRATE_P, MC_YAWRATE_P [1/s]
- ``G_RATE_I`` (3): MC_*RATE_I [1/s^2]; ``G_RATE_D`` (3): MC_*RATE_D [-]
- ``G_RATE_INT_LIM`` (3): MC_RR/PR/YR_INT_LIM [rad/s^2]
- ``G_RATE_MAX`` (3): MC_*RATE_MAX [rad/s] (deg/s as a parameter)
- ``G_POS_P`` (3): MPC_XY_P, MPC_XY_P, MPC_Z_P [1/s]
- ``G_VEL_P``/``G_VEL_I``/``G_VEL_D`` (3 each): MPC_{XY,XY,Z}_VEL_{P,I,D}_ACC
  [1/s], [1/s^2], [-]
- ``G_VEL_MAX_XY``, ``G_VEL_MAX_UP``, ``G_VEL_MAX_DN`` [m/s]
- ``G_TILT_MAX`` [rad] (MPC_TILTMAX_AIR, deg as a parameter)
- ``G_THR_MIN``, ``G_THR_MAX``, ``G_THR_XY_MARG``, ``G_THR_HOVER`` [of 4 f_max]
  (the hover thrust is informative: the step uses m g)

Pure data and conversion: no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from protocol.params import AUTOPILOT_PARAMS

G_ATT_P = 0
G_YAW_WEIGHT = 3
G_RATE_P = 4
G_RATE_I = 7
G_RATE_D = 10
G_RATE_INT_LIM = 13
G_RATE_MAX = 16
G_POS_P = 19
G_VEL_P = 22
G_VEL_I = 25
G_VEL_D = 28
G_VEL_MAX_XY = 31
G_VEL_MAX_UP = 32
G_VEL_MAX_DN = 33
G_TILT_MAX = 34
G_THR_MIN = 35
G_THR_MAX = 36
G_THR_XY_MARG = 37
G_THR_HOVER = 38
G_SIZE = 39

#: (offset in G, parameter name, conversion to SI) for every entry of G
GAIN_PARAMS: tuple[tuple[int, str, str], ...] = (
    (G_ATT_P + 0, "MC_ROLL_P", ""), (G_ATT_P + 1, "MC_PITCH_P", ""),
    (G_ATT_P + 2, "MC_YAW_P", ""), (G_YAW_WEIGHT, "MC_YAW_WEIGHT", ""),
    (G_RATE_P + 0, "MC_ROLLRATE_P", ""), (G_RATE_P + 1, "MC_PITCHRATE_P", ""),
    (G_RATE_P + 2, "MC_YAWRATE_P", ""),
    (G_RATE_I + 0, "MC_ROLLRATE_I", ""), (G_RATE_I + 1, "MC_PITCHRATE_I", ""),
    (G_RATE_I + 2, "MC_YAWRATE_I", ""),
    (G_RATE_D + 0, "MC_ROLLRATE_D", ""), (G_RATE_D + 1, "MC_PITCHRATE_D", ""),
    (G_RATE_D + 2, "MC_YAWRATE_D", ""),
    (G_RATE_INT_LIM + 0, "MC_RR_INT_LIM", ""), (G_RATE_INT_LIM + 1, "MC_PR_INT_LIM", ""),
    (G_RATE_INT_LIM + 2, "MC_YR_INT_LIM", ""),
    (G_RATE_MAX + 0, "MC_ROLLRATE_MAX", "deg"), (G_RATE_MAX + 1, "MC_PITCHRATE_MAX", "deg"),
    (G_RATE_MAX + 2, "MC_YAWRATE_MAX", "deg"),
    (G_POS_P + 0, "MPC_XY_P", ""), (G_POS_P + 1, "MPC_XY_P", ""), (G_POS_P + 2, "MPC_Z_P", ""),
    (G_VEL_P + 0, "MPC_XY_VEL_P_ACC", ""), (G_VEL_P + 1, "MPC_XY_VEL_P_ACC", ""),
    (G_VEL_P + 2, "MPC_Z_VEL_P_ACC", ""),
    (G_VEL_I + 0, "MPC_XY_VEL_I_ACC", ""), (G_VEL_I + 1, "MPC_XY_VEL_I_ACC", ""),
    (G_VEL_I + 2, "MPC_Z_VEL_I_ACC", ""),
    (G_VEL_D + 0, "MPC_XY_VEL_D_ACC", ""), (G_VEL_D + 1, "MPC_XY_VEL_D_ACC", ""),
    (G_VEL_D + 2, "MPC_Z_VEL_D_ACC", ""),
    (G_VEL_MAX_XY, "MPC_XY_VEL_MAX", ""), (G_VEL_MAX_UP, "MPC_Z_VEL_MAX_UP", ""),
    (G_VEL_MAX_DN, "MPC_Z_VEL_MAX_DN", ""), (G_TILT_MAX, "MPC_TILTMAX_AIR", "deg"),
    (G_THR_MIN, "MPC_THR_MIN", ""), (G_THR_MAX, "MPC_THR_MAX", ""),
    (G_THR_XY_MARG, "MPC_THR_XY_MARG", ""), (G_THR_HOVER, "MPC_THR_HOVER", ""),
)
#: the parameter names G is made of
GAIN_PARAM_NAMES = tuple(dict.fromkeys(name for _, name, _ in GAIN_PARAMS))
_DEFAULTS = {p.name: p.default for p in AUTOPILOT_PARAMS}


def gains_from_params(value: Callable[[str], float]) -> np.ndarray:
    """``G`` from parameter values by name (``value("MC_ROLL_P")`` ...), in the
    parameters' units (PX4's: deg, deg/s); converted to SI here."""
    G = np.zeros(G_SIZE)
    for off, name, conv in GAIN_PARAMS:
        x = float(value(name))
        G[off] = math.radians(x) if conv == "deg" else x
    return G


def default_gains() -> np.ndarray:
    """``G`` of the parameter table's defaults: the flyable controller's attitude and rate
    gains (attitude P (8, 8, 4) 1/s, yaw weight 0.4, rate P (25, 25, 10) 1/s, rate limits
    (10, 10, 5) rad/s), small rate integrals, no derivative, PX4's position and velocity
    gains (docs/autopilot.md)."""
    return gains_from_params(_DEFAULTS.__getitem__)


__all__ = ["G_ATT_P", "G_YAW_WEIGHT", "G_RATE_P", "G_RATE_I", "G_RATE_D", "G_RATE_INT_LIM",
           "G_RATE_MAX", "G_POS_P", "G_VEL_P", "G_VEL_I", "G_VEL_D", "G_VEL_MAX_XY",
           "G_VEL_MAX_UP", "G_VEL_MAX_DN", "G_TILT_MAX", "G_THR_MIN", "G_THR_MAX",
           "G_THR_XY_MARG", "G_THR_HOVER", "G_SIZE", "GAIN_PARAMS", "GAIN_PARAM_NAMES",
           "gains_from_params", "default_gains"]
