"""The onboard autopilot: PX4's multicopter cascade as pure numba kernels (no I/O).

position P -> velocity PID -> acceleration / thrust (tilt and thrust limits) -> attitude
from the thrust direction and yaw -> attitude P -> rate PID -> allocation with thrust
priority onto rotors in [f_min, f_max]. The attitude stage, the rate core and the
allocation are shared with the ground's flyable controller (``ground.control.flyable``
imports them from here), so that controller computes what it computed before.

Frames are the paper's: earth ENU, body FLU, quaternions Hamilton scalar-first body ->
earth, yaw psi from East counter-clockwise; SI units inside. Gains are vehicle parameters
with PX4's names (``protocol.params.AUTOPILOT_PARAMS``, ``sitl.autopilot.gains``).
docs/autopilot.md has the equations, the gains and their units.

Modules: ``cascade`` (the step, the setpoint and state layouts), ``position``,
``attitude``, ``rate``, ``allocation``, ``gains``.
"""

from sitl.autopilot.allocation import (
    SAT_CLAMP,
    SAT_COLLECTIVE,
    SAT_ROLL_PITCH,
    SAT_YAW,
    allocate_thrust_priority,
)
from sitl.autopilot.attitude import attitude_rate_setpoint, attitude_stage
from sitl.autopilot.cascade import (
    AP_ATTITUDE,
    AP_IDLE,
    AP_POSITION,
    AP_RATES,
    AP_SAT_RATE,
    INTEG_SIZE,
    PH_E,
    PH_FMAX,
    PH_FMIN,
    PH_G,
    PH_L,
    PH_MASS,
    PHYS_SIZE,
    SP_ACC,
    SP_POS,
    SP_Q,
    SP_RATES,
    SP_SIZE,
    SP_THRUST,
    SP_VEL,
    SP_YAW,
    SP_YAWRATE,
    autopilot_step,
    new_state,
    reset_state,
    yaw_of,
)
from sitl.autopilot.gains import G_SIZE, GAIN_PARAM_NAMES, default_gains, gains_from_params
from sitl.autopilot.position import (
    AP_SAT_THRUST,
    AP_SAT_TILT,
    AP_SAT_VEL,
    AP_SP_INVALID,
    bodyz_to_attitude,
)
from sitl.autopilot.rate import rate_pid_torque, rate_torque

__all__ = [
    "SP_POS", "SP_VEL", "SP_ACC", "SP_YAW", "SP_YAWRATE", "SP_Q", "SP_THRUST", "SP_RATES",
    "SP_SIZE", "AP_IDLE", "AP_POSITION", "AP_ATTITUDE", "AP_RATES", "INTEG_SIZE",
    "PH_MASS", "PH_G", "PH_L", "PH_E", "PH_FMIN", "PH_FMAX", "PHYS_SIZE", "G_SIZE",
    "GAIN_PARAM_NAMES", "SAT_COLLECTIVE", "SAT_ROLL_PITCH", "SAT_YAW", "SAT_CLAMP",
    "AP_SAT_TILT", "AP_SAT_THRUST", "AP_SAT_RATE", "AP_SAT_VEL", "AP_SP_INVALID",
    "default_gains", "gains_from_params", "reset_state", "new_state", "autopilot_step",
    "allocate_thrust_priority", "attitude_rate_setpoint", "attitude_stage", "rate_torque",
    "rate_pid_torque", "bodyz_to_attitude", "yaw_of",
]
