"""Control allocation (67) with thrust priority onto rotors in [f_min, f_max].

Moved here from ``ground/control/flyable.py`` unchanged (the ground re-imports it), so the
onboard autopilot and the ground's rotor-thrust link share one allocation. Rotor order and
signs are those of (3), as in ``sitl.model.dynamics.thrust_and_torque``:
``tau_x = L (f4 - f2)``, ``tau_y = L (f3 - f1)``, ``tau_z = E (f2 - f1 + f4 - f3)``.

Pure math: no I/O.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_JIT = {"cache": True}

# Saturation flags of one aircraft's allocation, a bit field.
SAT_COLLECTIVE = 1  # collective thrust outside [4 f_min, 4 f_max], clipped
SAT_ROLL_PITCH = 2  # roll/pitch torque scaled down
SAT_YAW = 4  # yaw torque scaled down
SAT_CLAMP = 8  # a rotor still had to be clamped


@njit(**_JIT)
def allocate_thrust_priority(
    f: float, tau: np.ndarray, L: float, E: float, f_min: float, f_max: float
) -> tuple[np.ndarray, int]:
    """Rotor thrusts by (67) within [f_min, f_max], thrust first.

    The collective thrust is kept (clipped to [4 f_min, 4 f_max] only if outside); the
    roll/pitch torque is scaled by the largest factor in [0, 1] that keeps every rotor in
    range, then the yaw torque likewise; a final clamp absorbs rounding. Returns the rotor
    thrusts and the SAT_* flags that were needed.
    """
    flags = 0
    if f > 4.0 * f_max:
        f = 4.0 * f_max
        flags |= SAT_COLLECTIVE
    elif f < 4.0 * f_min:
        f = 4.0 * f_min
        flags |= SAT_COLLECTIVE
    base = 0.25 * f
    # tuples: the array arithmetic without its allocations (one per operation)
    rp = (-0.5 * tau[1] / L, -0.5 * tau[0] / L, 0.5 * tau[1] / L, 0.5 * tau[0] / L)
    t = 0.25 * tau[2] / E
    yw = (t * -1.0, t * 1.0, t * -1.0, t * 1.0)
    s_rp = 1.0
    for k in range(4):
        if rp[k] > 0.0 and base + rp[k] > f_max:
            s_rp = min(s_rp, (f_max - base) / rp[k])
        elif rp[k] < 0.0 and base + rp[k] < f_min:
            s_rp = min(s_rp, (f_min - base) / rp[k])
    s_rp = max(0.0, s_rp)
    if s_rp < 1.0:
        flags |= SAT_ROLL_PITCH
    mid = (base + s_rp * rp[0], base + s_rp * rp[1], base + s_rp * rp[2], base + s_rp * rp[3])
    s_y = 1.0
    for k in range(4):
        if yw[k] > 0.0 and mid[k] + yw[k] > f_max:
            s_y = min(s_y, (f_max - mid[k]) / yw[k])
        elif yw[k] < 0.0 and mid[k] + yw[k] < f_min:
            s_y = min(s_y, (f_min - mid[k]) / yw[k])
    s_y = max(0.0, s_y)
    if s_y < 1.0:
        flags |= SAT_YAW
    out = np.empty(4)
    for k in range(4):
        v = mid[k] + s_y * yw[k]
        if v > f_max + 1e-12 or v < f_min - 1e-12:
            flags |= SAT_CLAMP
        out[k] = min(f_max, max(f_min, v))
    return out, flags


__all__ = ["SAT_COLLECTIVE", "SAT_ROLL_PITCH", "SAT_YAW", "SAT_CLAMP",
           "allocate_thrust_priority"]
