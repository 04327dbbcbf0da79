"""The compiled bound of a lockstep step: what a step would take with no Python between the
system calls and the compiled code (``quadswarm bench run`` prints it next to each case).

A lockstep step is a chain: the ground can compute round 1 only with every aircraft's
telemetry, the vehicles step only with every command of their host, and in between the
other side waits. So these parts of a step add to its chain of datagrams, one after the
other, and none of them is Python glue:

* ``floor_us``: the chain itself, the same processes and datagrams with no work
  (:func:`ground.bench.chain.null_chain`: the sockets' system calls and the wake-ups);
* ``kernels_us``: the ground's compiled control passes of the three rounds, measured in the
  case's own run (the summary's ``step_profile_us.inner``);
* ``derivative_puts_us``: Zenoh's ``put`` of the rounds-2 and 3 samples, which lies
  between round 1's pass and round 3's (measured in the run, as above);
* ``signing_us``: the ground signs all N commands before the last leaves, a host signs its
  K telemetry messages before its last leaves, and each side checks the last one it
  receives: ``(N + 1)`` hashes of a HIL_ACTUATOR_CONTROLS frame and ``(K + 1)`` of an
  ODOMETRY frame (:func:`signing_cost`, the real frames' SHA-256 of MAVLink signing);
* ``physics_us``: one host's ``advance_rows`` of its K vehicles (:func:`physics_cost`; the
  hosts of a case step in parallel).

Everything else of a step is Python around those calls: the bound says how fast the same
processes and wire could go if all of it were compiled, and how far the case is from it.
The order-1 samples' ``put`` and the records are left out (they overlap the telemetry's
arrival and the airframes' physics), so the bound is a lower one.
"""

from __future__ import annotations

import os
import time

import numpy as np

from protocol.framing import HIL_ACTUATOR_CONTROLS, hil_actuator_controls_payload, odometry_payload
from protocol.link import MavlinkLink, udp_socket
from protocol.mavlink import M
from protocol.signing import verify_signature

#: the lockstep control rate the bound's real-time factor is at
RATE_HZ = 250.0
_ODOMETRY = (M.MAVLINK_MSG_ID_ODOMETRY, M.MAVLink_odometry_message.crc_extra)


def _median_us(f, reps: int, setup=None) -> float:
    """The median wall time of ``f()`` (``setup()`` before each, not timed)."""
    f()
    out = np.empty(reps)
    for i in range(reps):
        if setup is not None:
            setup()
        t0 = time.perf_counter()
        f()
        out[i] = time.perf_counter() - t0
    return float(np.median(out) * 1e6)


def signing_cost(reps: int = 20000) -> dict:
    """Microseconds (median) of the SHA-256 of MAVLink signing over a signed ODOMETRY frame
    as the airframe sends it and a signed HIL_ACTUATOR_CONTROLS frame as the ground sends
    it (the same hash signs and checks a frame)."""
    key = os.urandom(32)
    sock = udp_socket("127.0.0.1", 0)
    try:
        link = MavlinkLink(sock, 1, 1, key=key, link_id=1)
        conv = ((1.0, 2.0, -3.0), (1.0, 0.0, 0.0, 0.0), (0.1, 0.2, 0.3), (0.1, 0.2, 0.3),
                (0.01, 0.02, 0.03))
        odo = link.pack_payload(*_ODOMETRY, odometry_payload(4000, conv))
        hil = link.pack_payload(*HIL_ACTUATOR_CONTROLS, hil_actuator_controls_payload(
            4000, [0.5, 0.5, 0.5, 0.5] + [0.0] * 12, 128, 1))
    finally:
        sock.close()
    if not (verify_signature(key, odo) and verify_signature(key, hil)):
        raise RuntimeError("signing_cost: the frames' signatures do not verify")
    return {"odometry_frame_bytes": len(odo), "controls_frame_bytes": len(hil),
            "odometry_us": _median_us(lambda: verify_signature(key, odo), reps),
            "controls_us": _median_us(lambda: verify_signature(key, hil), reps)}


def physics_cost(scenario, rows: int, reps: int = 2000) -> float:
    """Microseconds (median) of one ``advance_rows`` call stepping ``rows`` of the scenario's
    airframes (its first ``rows``, repeated if it has fewer) through one control period,
    as an airframe host steps them (the vehicles fly: their rotors hold them)."""
    from ground.ops.vehicle import airframe_config_from_scenario
    from sitl.vehicle.config import control_timing
    from sitl.vehicle.physics import Body, BodyRows, advance_rows

    if rows < 1:
        raise ValueError("physics_cost: rows must be at least 1")
    br = BodyRows(rows)
    nsub = 1
    for i in range(rows):
        cfg = airframe_config_from_scenario(scenario, i % scenario.n_aircraft)
        timing = control_timing(cfg.control_rate_hz, cfg.physics_rate_hz)
        nsub = timing.nsub
        body = Body(cfg, timing.dt_s)
        body.bind_rows(br, i)
        br.P[i] = body.P
        body.command([body.hover_thrust()] * 4)
        br.landed[i] = False
    idx = np.arange(rows, dtype=np.int64)
    ev = np.zeros(rows, dtype=np.int64)
    X0, motor0 = br.X.copy(), br.motor.copy()

    def setup() -> None:  # every call from the scenario's initial states
        br.X[:] = X0
        br.motor[:] = motor0

    def step() -> None:
        advance_rows(br.X, br.motor, br.cmd, br.P, br.frozen, br.landed, idx, nsub, ev)

    us = _median_us(step, reps, setup)
    if np.any(br.frozen) or not np.all(np.isfinite(br.X)):  # frozen stays once set
        raise RuntimeError("physics_cost: the bodies did not stay in flight")
    return us


def compiled_bound(row: dict, floor_us: float, signing: dict, physics_us: float) -> dict:
    """The bound of one ``bench run`` case (module docstring): its parts, their sum in
    microseconds per step, the real-time factor at :data:`RATE_HZ` it allows, and the case's
    own step."""
    n, k = row["n_aircraft"], row["airframes_per_process"]
    inner = row["ground_step_profile_us"].get("inner", {})
    parts = {
        "floor_us": floor_us,
        "kernels_us": float(inner.get("kernels", 0.0)),
        "derivative_puts_us": float(inner.get("derivative_puts", 0.0)),
        "signing_us": (n + 1) * signing["controls_us"] + (k + 1) * signing["odometry_us"],
        "physics_us": physics_us,
    }
    bound = sum(parts.values())
    step = 1e6 * row["loop_wall_s"] / (row["sim_s"] * RATE_HZ)
    return {**parts, "bound_us": bound, "bound_real_time_factor": 1e6 / (RATE_HZ * bound),
            "step_us": step, "python_share": max(0.0, 1.0 - bound / step)}


__all__ = ["RATE_HZ", "compiled_bound", "physics_cost", "signing_cost"]
