"""The real-time failsafe of direct actuator control: armed, the rotors driven by
HIL_ACTUATOR_CONTROLS, and no valid one for QS_FS_TIMEOUT (the onboard autopilot's modes
have their own: offboard loss -> HOLD, ``sitl.vehicle.commander``).

QS_FS_ACTION 0 cuts the motors, 1 holds the hover thrust; the vehicle says so in a
STATUSTEXT, reports system status CRITICAL at once (a HEARTBEAT on every link) and logs
it. The next valid command ends the failsafe. Lockstep has no failsafe: there the
vehicle's clock waits for its commands.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from protocol.mavlink import M

if TYPE_CHECKING:
    from sitl.vehicle.vehicle import Airframe

log = logging.getLogger("quadswarm.airframe")


class Failsafe:
    """Failsafe settings (QS_FS_TIMEOUT, QS_FS_ACTION) and state."""

    def __init__(self, timeout_s: float, action: int) -> None:
        self.timeout_s = float(timeout_s)
        self.action = int(action)  # 0 cut motors, 1 hover thrust
        self.active = False

    def due(self, v: Airframe, now: float) -> bool:
        """True when the failsafe must start now."""
        return (v.armed and not self.active and not v.crashed and v.commander.flies_rotors
                and now - v.last_cmd_wall > self.timeout_s)

    def deadline(self, v: Airframe) -> float | None:
        """When the failsafe would start if no command comes (None: it cannot)."""
        if v.armed and not self.active and v.commander.flies_rotors:
            return v.last_cmd_wall + self.timeout_s + 1e-4
        return None

    def enter(self, v: Airframe, now: float) -> None:
        self.active = True
        v.count("QS_FS_COUNT")
        f = v.body.hover_thrust() if self.action == 1 else 0.0
        v.body.cmd[0, :] = f
        action = "hover thrust" if self.action == 1 else "motors cut"
        text = f"failsafe: no command {now - v.last_cmd_wall:.2f}s, {action}"
        log.error("%s at t=%.3f s", text, v.t_us / 1e6)
        v.statustext(M.MAV_SEVERITY_CRITICAL, text)
        # the status change at once, not at the next heartbeat
        for link, _ in v.streams.links:
            msg = v.streams.build_safe(v, M.MAVLINK_MSG_ID_HEARTBEAT, link)
            if msg is not None:
                link.send(msg)

    def clear(self, v: Airframe) -> None:
        """A valid command came: the failsafe ends."""
        if self.active:
            self.active = False
            log.warning("failsafe cleared at t=%.3f s: commands resumed", v.t_us / 1e6)
            v.statustext(M.MAV_SEVERITY_NOTICE, "failsafe cleared: commands resumed")


__all__ = ["Failsafe"]
