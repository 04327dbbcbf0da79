"""The vehicle's physics: the compiled step :func:`advance` and the :class:`Body` it moves.

One aircraft as a one-row swarm of ``sitl.model.dynamics.rk4_step`` (rotor thrusts held
over each physics step), with the physical parameters packed into the few arrays the
kernel takes. :func:`advance_rows` steps several bodies (rows of shared arrays, see
:meth:`Body.bind_rows`) in one call with the same arithmetic per row, for a process that
hosts several vehicles (``sitl.vehicle.host``). Pure math: no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sitl.model.dynamics import hover_thrust_n, rk4_step
from sitl.model.state import QUAT, QUAT0, RATE, RATE0, STATE_SIZE, VEL, VEL0, Z
from sitl.vehicle.config import AirframeConfig, default

#: a state or rotor thrust this large (or NaN, infinite) has diverged: a crash. Far beyond
#: any flight (1e15 m, m/s, rad/s, N) and far inside float32 telemetry (3.4e38).
STATE_LIMIT = 1e15
#: what :func:`advance` returns
FLYING, GROUND_CONTACT, NONFINITE, TOUCHDOWN, LIFTOFF = 0, 1, 2, 3, 4
#: the layout of :func:`advance`'s parameter vector ``P``
P_SIZE = 26


@njit(cache=True)
def _rest(x, level) -> None:
    """On the ground: z = 0, still; with ``level`` the attitude is levelled (yaw kept)."""
    x[Z] = 0.0
    for c in range(3):
        x[VEL0 + c] = 0.0
        x[RATE0 + c] = 0.0
    if level:
        w, qx, qy, qz = x[QUAT0], x[QUAT0 + 1], x[QUAT0 + 2], x[QUAT0 + 3]
        psi = math.atan2(2.0 * (w * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        x[QUAT0] = math.cos(0.5 * psi)
        x[QUAT0 + 1] = 0.0
        x[QUAT0 + 2] = 0.0
        x[QUAT0 + 3] = math.sin(0.5 * psi)


@njit(cache=True)
def advance(X, motor, cmd, P, frozen, landed, nsub):
    """``nsub`` RK4 steps of ``sitl.model.dynamics.rk4_step`` in place.

    Returns FLYING; GROUND_CONTACT (z <= 0 too fast or too tilted: a crash) or NONFINITE (a
    value NaN, infinite or >= STATE_LIMIT in magnitude: the step is not taken, X keeps the
    last finite state) on the step it happens; else TOUCHDOWN or LIFTOFF when the vehicle
    landed or left the ground during these steps. A touchdown (z <= 0 with a descent rate
    at most ``P[24]`` m/s and a tilt whose cosine is at least ``P[25]``) is a landing: from
    then on (``landed``) the ground carries the vehicle, which rests (z = 0, still, level)
    until its rotors lift it (z > 0 after a step).

    ``P`` packs the parameters (few arguments: numba's call overhead grows with them):
    ``[dt, g, mass, L, E, tau, J (9), Jinv (9), land_vz_max, land_cos_tilt_min]``.
    """
    dt, g = P[0], P[1]
    mass, L, E, tau = P[2:3], P[3:4], P[4:5], P[5:6]
    J = P[6:15].reshape((1, 3, 3))
    Jinv = P[15:24].reshape((1, 3, 3))
    event = FLYING
    for _ in range(nsub):
        Xn, Mn = rk4_step(X, motor, cmd, dt, mass, J, Jinv, L, E, tau, g, frozen)
        for i in range(Xn.shape[1]):
            if not abs(Xn[0, i]) < STATE_LIMIT:  # also true for NaN
                frozen[0] = True
                return NONFINITE
        for i in range(4):
            if not abs(Mn[0, i]) < STATE_LIMIT:
                frozen[0] = True
                return NONFINITE
        if landed[0]:
            if Xn[0, Z] <= 0.0:  # the ground carries it: nothing moves but the rotors
                Xn[0, :] = X[0, :]
                _rest(Xn[0], False)
            else:
                landed[0] = False
                event = LIFTOFF
        X[:, :] = Xn
        motor[:, :] = Mn
        if not frozen[0] and not landed[0] and X[0, Z] <= 0.0:
            x = X[0]
            cos_tilt = 1.0 - 2.0 * (x[QUAT0 + 1] ** 2 + x[QUAT0 + 2] ** 2)
            if x[VEL0 + 2] >= -P[24] and cos_tilt >= P[25]:
                landed[0] = True
                _rest(x, True)
                event = TOUCHDOWN
            else:
                frozen[0] = True
                return GROUND_CONTACT
    return event


@njit(cache=True)
def advance_rows(X, motor, cmd, P, frozen, landed, rows, nsub, events):
    """:func:`advance` of the bodies in ``rows`` of the stacked arrays (``X`` (n, 13),
    ``motor`` / ``cmd`` (n, 4), ``P`` (n, P_SIZE), ``frozen`` / ``landed`` (n,)), all with
    the same ``dt`` = P[r, 0], ``g`` = P[r, 1] and ``nsub``, in one call; ``events[j]`` gets
    what :func:`advance` would return for row ``rows[j]``.

    Every row goes through the very operations :func:`advance` applies to a one-row swarm
    (``rk4_step`` is row by row: no value of one row enters another's arithmetic), so the
    results are bit for bit those of one :func:`advance` per row: a row that crashes (or
    diverges) in a sub-step keeps what :func:`advance` would leave and takes no further
    sub-step."""
    n = rows.shape[0]
    Xg = np.empty((n, X.shape[1]))
    Mg = np.empty((n, 4))
    Cg = np.empty((n, 4))
    fz = np.empty(n, dtype=np.bool_)
    ld = np.empty(n, dtype=np.bool_)
    mass = np.empty(n)
    L = np.empty(n)
    E = np.empty(n)
    tau = np.empty(n)
    J = np.empty((n, 3, 3))
    Jinv = np.empty((n, 3, 3))
    for j in range(n):
        r = rows[j]
        Xg[j, :] = X[r, :]
        Mg[j, :] = motor[r, :]
        Cg[j, :] = cmd[r, :]
        fz[j] = frozen[r]
        ld[j] = landed[r]
        mass[j] = P[r, 2]
        L[j] = P[r, 3]
        E[j] = P[r, 4]
        tau[j] = P[r, 5]
        J[j] = P[r, 6:15].reshape((3, 3))
        Jinv[j] = P[r, 15:24].reshape((3, 3))
    dt, g = P[rows[0], 0], P[rows[0], 1]
    done = np.zeros(n, dtype=np.bool_)
    ev = np.zeros(n, dtype=np.int64)  # FLYING
    for _ in range(nsub):
        Xn, Mn = rk4_step(Xg, Mg, Cg, dt, mass, J, Jinv, L, E, tau, g, fz)
        for j in range(n):
            if done[j]:
                continue
            bad = False
            for i in range(Xn.shape[1]):
                if not abs(Xn[j, i]) < STATE_LIMIT:  # also true for NaN
                    bad = True
                    break
            for i in range(4):
                if not abs(Mn[j, i]) < STATE_LIMIT:
                    bad = True
            if bad:
                fz[j] = True
                done[j] = True
                ev[j] = NONFINITE
                continue
            if ld[j]:
                if Xn[j, Z] <= 0.0:
                    Xn[j, :] = Xg[j, :]
                    _rest(Xn[j], False)
                else:
                    ld[j] = False
                    ev[j] = LIFTOFF
            Xg[j, :] = Xn[j, :]
            Mg[j, :] = Mn[j, :]
            if not fz[j] and not ld[j] and Xg[j, Z] <= 0.0:
                x = Xg[j]
                cos_tilt = 1.0 - 2.0 * (x[QUAT0 + 1] ** 2 + x[QUAT0 + 2] ** 2)
                if x[VEL0 + 2] >= -P[rows[j], 24] and cos_tilt >= P[rows[j], 25]:
                    ld[j] = True
                    _rest(x, True)
                    ev[j] = TOUCHDOWN
                else:
                    fz[j] = True
                    done[j] = True
                    ev[j] = GROUND_CONTACT
    for j in range(n):
        r = rows[j]
        X[r, :] = Xg[j, :]
        motor[r, :] = Mg[j, :]
        frozen[r] = fz[j]
        landed[r] = ld[j]
        events[j] = ev[j]


class Body:
    """State (``X``, sitl.model.state layout), rotor thrusts and physical parameters of one
    aircraft, as ``(1, ...)`` arrays for :func:`advance`. After changing a parameter call
    :meth:`pack`."""

    def __init__(self, cfg: AirframeConfig, dt_s: float) -> None:
        self.X = np.array([np.asarray(cfg.initial_state, dtype=float)])
        self.motor = np.zeros((1, 4))  # thrusts produced, N (lag: follows cmd)
        self.cmd = np.zeros((1, 4))  # thrusts commanded, N
        self.frozen = np.zeros(1, dtype=np.bool_)  # crashed: no more integration
        # carried by the ground (a landed start at z = 0, or after a soft touchdown)
        self.landed = np.array([self.X[0, Z] <= 0.0])
        self.land_vz_max = default("QS_LAND_VZ_MAX")
        self.land_tilt_max_deg = default("QS_LAND_TILT_MAX")
        self.mass = np.array([cfg.mass_kg])
        self.J = np.array([np.asarray(cfg.inertia_kg_m2, dtype=float)])
        self.Jinv = np.linalg.inv(self.J)
        self.L = np.array([cfg.arm_length_m])
        self.E = np.array([cfg.yaw_coefficient_m])
        self.tau = np.array([cfg.motor_time_constant_s])
        self.fmax = float(cfg.rotor_thrust_max_n)
        self.fmin = float(cfg.rotor_thrust_min_n)
        self.reversible = bool(cfg.reversible)
        self.g = float(cfg.g_m_s2)
        self.dt = dt_s
        self.P = self.pack()

    def pack(self) -> np.ndarray:
        """The parameter vector of :func:`advance` (rebuilt when a parameter changes)."""
        self.P = np.concatenate([[self.dt, self.g, self.mass[0], self.L[0], self.E[0],
                                  self.tau[0]], self.J[0].ravel(), self.Jinv[0].ravel(),
                                 [self.land_vz_max,
                                  math.cos(math.radians(self.land_tilt_max_deg))]])
        # the onboard autopilot's view (sitl.autopilot.autopilot_step)
        self.phys = np.array([self.mass[0], self.g, self.L[0], self.E[0],
                              self.fmin if not self.reversible else -self.fmax, self.fmax])
        return self.P

    def compile(self) -> None:
        """Compile (or load from numba's cache) :func:`advance` on copies of the state."""
        advance(self.X.copy(), self.motor.copy(), self.cmd.copy(), self.pack(),
                self.frozen.copy(), self.landed.copy(), 0)

    def bind_rows(self, rows: BodyRows, i: int) -> None:
        """Move the state into row ``i`` of ``rows`` (the host's stacked arrays): ``X``,
        ``motor``, ``cmd``, ``frozen`` and ``landed`` become one-row views of it, so every
        user of the body (streams, commander, parameters) reads and writes the same memory
        that :func:`advance_rows` steps. Values are copied, unchanged."""
        for name in ("X", "motor", "cmd", "frozen", "landed"):
            store = getattr(rows, name)
            store[i] = getattr(self, name)[0]
            setattr(self, name, store[i:i + 1])

    def advance(self, nsub: int) -> int:
        """``nsub`` physics steps: what :func:`advance` returns."""
        return advance(self.X, self.motor, self.cmd, self.P, self.frozen, self.landed, nsub)

    def set_inertia(self, J: np.ndarray) -> None:
        self.J[0] = J
        self.Jinv[0] = np.linalg.inv(J)

    def command(self, thrusts_n) -> None:
        """Command four rotor thrusts (clamped to [fmin, fmax] unless reversible)."""
        c = self.cmd[0]
        if self.reversible:
            c[0], c[1], c[2], c[3] = thrusts_n
        else:
            lo, hi = self.fmin, self.fmax
            f0, f1, f2, f3 = thrusts_n
            c[0] = min(hi, max(lo, f0))
            c[1] = min(hi, max(lo, f1))
            c[2] = min(hi, max(lo, f2))
            c[3] = min(hi, max(lo, f3))

    def rest_on_ground(self) -> None:
        """After ground contact: on the ground, still, rotors off."""
        x = self.X[0]
        x[Z] = 0.0
        x[VEL] = 0.0
        x[RATE] = 0.0
        self.motor[:] = 0.0
        self.cmd[:] = 0.0

    def hold_still(self) -> None:
        """After a non-finite state: the last finite state, still, rotors off."""
        x = self.X[0]
        x[VEL] = 0.0
        x[RATE] = 0.0
        self.motor[:] = 0.0
        self.cmd[:] = 0.0

    def hover_thrust(self) -> float:
        """Per-rotor thrust that holds the aircraft (within the rotor range)."""
        f = hover_thrust_n(float(self.mass[0]), self.g)
        return f if self.reversible else min(self.fmax, max(self.fmin, f))

    def specific_force(self, flying: bool) -> tuple[float, float, float]:
        """What an accelerometer reads, body FLU, m/s^2: the rotor thrust per mass while
        ``flying`` (and not carried by the ground), else the support that carries g (held before
        the start, or on the ground)."""
        if flying and not self.landed[0]:
            m = self.motor[0]
            return 0.0, 0.0, float(m[0] + m[1] + m[2] + m[3]) / float(self.mass[0])
        w, x, y, z = self.X[0, QUAT].tolist()
        g = self.g
        return 2 * (x * z - w * y) * g, 2 * (y * z + w * x) * g, (w * w - x * x - y * y + z * z) * g


class BodyRows:
    """The stacked state of ``n`` bodies (rows) for :func:`advance_rows`: each
    :class:`Body` bound to a row (:meth:`Body.bind_rows`) keeps one-row views of it."""

    def __init__(self, n: int) -> None:
        self.X = np.zeros((n, STATE_SIZE))
        self.motor = np.zeros((n, 4))
        self.cmd = np.zeros((n, 4))
        self.frozen = np.zeros(n, dtype=np.bool_)
        self.landed = np.zeros(n, dtype=np.bool_)
        self.P = np.zeros((n, P_SIZE))


def compile_rows() -> None:
    """Compile (or load from numba's cache) :func:`advance_rows` on a throw-away row."""
    rows = BodyRows(1)
    rows.X[0, 6] = 1.0
    advance_rows(rows.X, rows.motor, rows.cmd, rows.P, rows.frozen, rows.landed,
                 np.zeros(1, dtype=np.int64), 0, np.zeros(1, dtype=np.int64))


__all__ = ["Body", "BodyRows", "advance", "advance_rows", "compile_rows", "STATE_LIMIT",
           "FLYING", "GROUND_CONTACT", "NONFINITE", "TOUCHDOWN", "LIFTOFF", "P_SIZE"]
