"""The vehicle's commander: PX4's flight modes, arming, and what the onboard autopilot flies.

Modes (``protocol.px4``), with PX4's semantics where PX4 has them:

- HOLD (AUTO_LOITER, the mode at boot): on the ground, motors idle; in the air, hold the
  position and heading where the mode was entered.
- TAKEOFF (MAV_CMD_NAV_TAKEOFF or DO_SET_MODE): armed and landed only; climb at
  MPC_TKO_SPEED above the take-off point to the command's altitude (param7, AMSL; NaN:
  MIS_TAKEOFF_ALT above the take-off point), then HOLD there.
- LAND (MAV_CMD_NAV_LAND or DO_SET_MODE): hold x, y and descend at MPC_LAND_SPEED; a soft
  touchdown is a landing (``sitl.vehicle.physics``); COM_DISARM_LAND s later the vehicle
  disarms and is in HOLD.
- OFFBOARD: entered only while an offboard setpoint (SET_ATTITUDE_TARGET or
  SET_POSITION_TARGET_LOCAL_NED) is fresh (younger than COM_OF_LOSS_T); flies the latest
  one; when none came for COM_OF_LOSS_T: HOLD, with a STATUSTEXT.
- Direct actuators: HIL_ACTUATOR_CONTROLS (the ground's rotor-thrust link) drive the rotors
  themselves, bypassing the autopilot; the vehicle reports OFFBOARD (PX4's offboard
  actuator control of old) until another mode is chosen.

Arming is refused with a reason (COMMAND_ACK DENIED and a STATUSTEXT) when the vehicle has
crashed, or in OFFBOARD without a fresh setpoint; param2 = 21196 forces it. Disarming in
the air is refused while the autopilot flies (TAKEOFF, HOLD, LAND, OFFBOARD setpoints) unless
forced; under direct actuator control it is the controlling ground's call.

Freshness of setpoints is measured in simulation time in lockstep (the vehicle's clock only
moves with its commands) and on the wall clock in real time. The onboard autopilot runs
once per control period (QS_CTRL_RATE) on the true state, its rotor thrusts held over the
period's physics steps, exactly as the ground's rotor commands are.
"""

from __future__ import annotations

import logging
import math
import time
from typing import TYPE_CHECKING

import numpy as np

from protocol import px4
from protocol.mavlink import M
from protocol.setpoints import SP_POS, SP_SIZE, SP_VEL, SP_YAW, SP_YAWRATE
from sitl.autopilot import (
    AP_IDLE,
    AP_POSITION,
    INTEG_SIZE,
    autopilot_step,
    gains_from_params,
    reset_state,
)
from sitl.model.state import POS, QUAT, VEL, Z

if TYPE_CHECKING:
    from sitl.vehicle.vehicle import Airframe

log = logging.getLogger("quadswarm.airframe")

FORCE_MAGIC = 21196.0  # PX4's param2 that forces arming / disarming
TAKEOFF_REACHED_M = 0.1  # within this of the take-off altitude: HOLD
TAKEOFF_BRAKE_S = 0.7  # the climb setpoint's approach time constant near the altitude
LANDED_IDLE = (px4.HOLD, px4.LAND, px4.TAKEOFF)
REFUSALS_LOGGED = 10


def _yaw(q) -> float:
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class Commander:
    """Mode, arming and the autopilot's setpoint of one vehicle (module docstring)."""

    def __init__(self, v: Airframe, values: dict[str, float]) -> None:
        self.v = v
        self.values = values  # autopilot and commander parameters by name
        self.G = gains_from_params(self.values.__getitem__)
        self.integ = np.zeros(INTEG_SIZE)
        self.rotors = np.zeros(4)
        self.mode: px4.Mode = px4.HOLD
        self.direct = False  # HIL_ACTUATOR_CONTROLS drive the rotors
        self.kind = AP_IDLE
        self.sp = np.full(SP_SIZE, np.nan)
        self.offboard_kind = AP_IDLE
        self.offboard_sp = np.full(SP_SIZE, np.nan)
        self.offboard_at = -math.inf  # when the last offboard setpoint came (clock: _now)
        self.takeoff_z = 0.0
        self.takeoff_from_z = 0.0
        self.takeoff_zc = 0.0
        self.touchdown_at: float | None = None
        self.flags = 0  # the allocation's SAT_* flags of the last step
        self.refused = 0  # setpoints dropped

    def compile(self) -> None:
        """Compile (or load from numba's cache) the autopilot before the ready line: a first
        call mid-flight would stall the vehicle's clock for as long."""
        body = self.v.body
        autopilot_step(body.X[0].copy(), AP_POSITION, np.zeros(SP_SIZE), self.G,
                       np.zeros(INTEG_SIZE), 0.004, body.phys, body.J[0].copy(), np.zeros(4))

    # -- parameters -----------------------------------------------------------------------
    def set_value(self, name: str, x: float) -> bool:
        self.values[name] = float(x)
        self.G = gains_from_params(self.values.__getitem__)
        return True

    def value(self, name: str) -> float:
        return self.values[name]

    # -- clocks ---------------------------------------------------------------------------
    def _now(self) -> float:
        """Seconds on the clock freshness is measured with (module docstring)."""
        v = self.v
        return v.t_us / 1e6 if v.lockstep else time.monotonic()

    def offboard_fresh(self) -> bool:
        return self._now() - self.offboard_at <= self.values["COM_OF_LOSS_T"]

    # -- status ---------------------------------------------------------------------------
    @property
    def flies_rotors(self) -> bool:
        """The rotors are the ground's (direct actuator control, or the generic vehicle,
        which has no autopilot): the autopilot does not run."""
        return self.direct or self.v.personality == "generic"

    @property
    def landed(self) -> bool:
        return bool(self.v.body.landed[0])

    def landed_state(self) -> int:
        v = self.v
        if v.crashed or self.landed:
            return M.MAV_LANDED_STATE_ON_GROUND
        if not v.started:  # held where the scenario put it until the clock starts
            return M.MAV_LANDED_STATE_ON_GROUND if v.body.X[0, Z] <= 0.0 else \
                M.MAV_LANDED_STATE_IN_AIR
        if self.mode == px4.TAKEOFF:
            return M.MAV_LANDED_STATE_TAKEOFF
        if self.mode == px4.LAND:
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

    def arm_refusal(self) -> str | None:
        """Why arming is refused now (None: armable)."""
        v = self.v
        if v.crashed:
            return "vehicle crashed"
        if self.mode == px4.OFFBOARD and not self.direct and not self.offboard_fresh():
            return "no offboard setpoint"
        if self.mode == px4.LAND and not self.landed:
            return "landing"
        return None

    # -- modes ----------------------------------------------------------------------------
    def set_mode(self, mode: px4.Mode, why: str = "") -> str | None:
        """Switch to ``mode``; the reason when refused (None: done)."""
        v = self.v
        if mode == px4.OFFBOARD and not self.offboard_fresh():
            return "offboard: no fresh setpoint"
        if mode == px4.MANUAL:
            return "manual: no RC input on this vehicle"
        if mode == px4.TAKEOFF:
            return self.takeoff(math.nan)
        self.direct = False
        if mode != self.mode:
            log.info("mode %s -> %s at t=%.3f s%s", self.mode.name, mode.name, v.t_us / 1e6,
                     f" ({why})" if why else "")
        self.mode = mode
        self._enter(mode)
        return None

    def _enter(self, mode: px4.Mode) -> None:
        x = self.v.body.X[0]
        if mode == px4.HOLD or mode == px4.LAND:
            self.sp = np.full(SP_SIZE, np.nan)
            self.sp[SP_POS:SP_POS + 3] = x[POS]
            self.sp[SP_YAW] = _yaw(x[QUAT])
            if mode == px4.LAND:
                self.sp[SP_POS + 2] = np.nan
                self.sp[SP_VEL + 2] = -self.values["MPC_LAND_SPEED"]
        self.kind = AP_POSITION

    def takeoff(self, altitude_amsl: float) -> str | None:
        """MAV_CMD_NAV_TAKEOFF (module docstring); the reason when refused."""
        v = self.v
        if not v.armed:
            return "takeoff: not armed"
        if not self.landed and v.started:
            return "takeoff: already flying"
        x = v.body.X[0]
        home_alt = v.streams.tel.home_alt
        z_target = (altitude_amsl - home_alt if math.isfinite(altitude_amsl)
                    else x[Z] + self.values["MIS_TAKEOFF_ALT"])
        if z_target <= x[Z]:
            return f"takeoff: altitude {z_target:.2f} m not above the vehicle"
        self.direct = False
        self.mode = px4.TAKEOFF
        self.takeoff_from_z = float(x[Z])
        self.takeoff_z = float(z_target)
        self.takeoff_zc = float(x[Z])  # the climbing altitude setpoint
        self.sp = np.full(SP_SIZE, np.nan)
        self.sp[SP_POS:SP_POS + 3] = x[POS]
        self.sp[SP_YAW] = _yaw(x[QUAT])
        self.kind = AP_POSITION
        log.info("takeoff to z=%.2f m at t=%.3f s", z_target, v.t_us / 1e6)
        return None

    def on_direct(self) -> None:
        """A HIL_ACTUATOR_CONTROLS was accepted: direct actuator control (OFFBOARD)."""
        if not self.direct:
            self.direct = True
            self.mode = px4.OFFBOARD

    def on_setpoint(self, kind: int, sp: np.ndarray) -> None:
        """A valid offboard setpoint: kept as the latest; flown in OFFBOARD."""
        self.offboard_kind = kind
        self.offboard_sp = sp
        self.offboard_at = self._now()
        if self.mode == px4.OFFBOARD:
            self.direct = False

    # -- landing and touchdown ------------------------------------------------------------
    def on_touchdown(self) -> None:
        v = self.v
        self.touchdown_at = v.t_us / 1e6
        reset_state(self.integ)
        log.info("touchdown at t=%.3f s (mode %s)", v.t_us / 1e6, self.mode.name)
        v.statustext(M.MAV_SEVERITY_INFO, "landing detected")

    def on_liftoff(self) -> None:
        self.touchdown_at = None

    # -- the control step -----------------------------------------------------------------
    def _mode_logic(self) -> None:
        """Mode transitions that depend on time and state (offboard loss, take-off reached,
        disarm after landing)."""
        v = self.v
        t = v.t_us / 1e6
        if self.mode == px4.OFFBOARD and not self.direct and not self.offboard_fresh():
            text = f"offboard lost: no setpoint for {self.values['COM_OF_LOSS_T']:g} s, HOLD"
            log.warning("%s at t=%.3f s", text, t)
            v.statustext(M.MAV_SEVERITY_WARNING, text)
            self.set_mode(px4.HOLD, "offboard lost")
        if self.mode == px4.TAKEOFF:
            # the climb setpoint: MPC_TKO_SPEED, slowing down exponentially (time constant
            # TAKEOFF_BRAKE_S) near the altitude so that it is reached without a velocity
            # step, hence without overshoot
            z = v.body.X[0, Z]
            speed = min(self.values["MPC_TKO_SPEED"],
                        max(0.0, self.takeoff_z - self.takeoff_zc) / TAKEOFF_BRAKE_S)
            self.takeoff_zc = min(self.takeoff_z, self.takeoff_zc + speed * v.period_us / 1e6)
            self.sp[SP_POS + 2] = self.takeoff_zc
            self.sp[SP_VEL + 2] = speed
            if abs(z - self.takeoff_z) < TAKEOFF_REACHED_M:
                self.mode = px4.HOLD
                self.sp[SP_POS + 2] = self.takeoff_z
                self.sp[SP_VEL + 2] = np.nan
                log.info("takeoff reached z=%.2f m at t=%.3f s: HOLD", z, t)
        if (self.touchdown_at is not None and v.armed and self.landed
                and self.mode in LANDED_IDLE
                and t - self.touchdown_at >= self.values["COM_DISARM_LAND"]):
            v.disarm("landed")
            self.mode = px4.HOLD
            self._enter(px4.HOLD)

    def control(self) -> None:
        """One control period's rotor thrusts from the onboard autopilot (not under direct
        actuator control, where the ground's thrusts are held as they came)."""
        v = self.v
        if self.flies_rotors:
            return
        self._mode_logic()
        body = v.body
        if not v.armed or v.crashed:
            body.cmd[0, :] = 0.0
            reset_state(self.integ)
            return
        if self.mode == px4.OFFBOARD:
            kind, sp = self.offboard_kind, self.offboard_sp
        elif self.landed and self.mode != px4.TAKEOFF:
            kind, sp = AP_IDLE, self.sp
        else:
            kind, sp = self.kind, self.sp
        if self.landed and kind != AP_IDLE and self.mode != px4.OFFBOARD \
                and self.mode != px4.TAKEOFF:
            kind = AP_IDLE
        if not math.isfinite(sp[SP_YAWRATE]) and kind == AP_POSITION \
                and not math.isfinite(sp[SP_YAW]):
            sp = sp.copy()
            sp[SP_YAW] = _yaw(body.X[0, QUAT])
        self.flags = autopilot_step(body.X[0], kind, sp, self.G, self.integ, v.period_us / 1e6,
                                    body.phys, body.J[0], self.rotors)
        body.command(self.rotors)

    # -- offboard setpoints from the wire (helpers for ``commands``) -----------------------
    def report_refused(self, why: str) -> None:
        """A setpoint dropped (counted by the caller): the first few are logged."""
        self.refused += 1
        if self.refused <= REFUSALS_LOGGED:
            log.warning("setpoint dropped: %s", why)

    def current_yaw(self) -> float:
        return _yaw(self.v.body.X[0, QUAT])

    def current_position(self) -> np.ndarray:
        return self.v.body.X[0, POS].copy()

    def current_velocity(self) -> np.ndarray:
        return self.v.body.X[0, VEL].copy()


__all__ = ["Commander", "FORCE_MAGIC"]
