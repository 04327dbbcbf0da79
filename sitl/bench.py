"""``quadswarm bench airframe``: the airframe process's latency and pacing on loopback.

* Lockstep round trip: a lean client receives step k's ODOMETRY, answers at once with the
  (pre-packed) HIL_ACTUATOR_CONTROLS for step k and times until step k+1's ODOMETRY
  arrives: the airframe's receive, decode, checks, physics (4 RK4 steps at 1 kHz), encode and
  send, plus two loopback UDP hops. Median and p99 in microseconds (goal: median <= 100 us).
* Real-time pacing at 250 Hz: arrival intervals of ODOMETRY at the client against the
  nominal 4 ms; p99 and max of the absolute deviation, in microseconds.
"""

from __future__ import annotations

import struct
import time

import numpy as np

from protocol.mavlink import M
from sitl.pytest_plugin import start_airframe

_ODO = M.MAVLINK_MSG_ID_ODOMETRY
_Q = struct.Struct("<Q")


def _odometry_time(data: bytes) -> int | None:
    """time_usec of a datagram holding one MAVLink 2 ODOMETRY frame (else None)."""
    if len(data) > 18 and data[0] == 0xFD and (data[7] | data[8] << 8 | data[9] << 16) == _ODO:
        return _Q.unpack_from(data, 10)[0]
    return None


def lockstep_round_trip(steps: int = 5000, warmup: int = 200, spin_us: float = 0.0) -> dict:
    a = start_airframe("--quiet", "--spin-us", str(spin_us))
    try:
        c = a.client
        assert c.arm().result == M.MAV_RESULT_ACCEPTED
        hover = [0.25 * 0.5 * 9.81 / 4.0] * 4
        period = 4000
        total = steps + warmup
        cmds = [c.pack(c.actuators_msg(k * period, hover)) for k in range(total + 1)]
        sock, target = c.sock, c.target
        sock.settimeout(5.0)
        c.odometry(0)
        sock.sendto(cmds[0], target)
        rts = np.empty(total)
        k = 1
        t_prev = None
        while k <= total:
            data = sock.recv(65535)
            t_rx = time.perf_counter_ns()
            tu = _odometry_time(data)
            if tu != k * period:
                continue
            sock.sendto(cmds[k], target)
            if t_prev is not None:
                rts[k - 2] = (t_rx - t_prev) / 1000.0
            t_prev = t_rx
            k += 1
        rt = rts[warmup:total - 1]
        return {"steps": int(rt.size), "median_us": float(np.median(rt)),
                "p99_us": float(np.percentile(rt, 99)), "mean_us": float(rt.mean()),
                "min_us": float(rt.min())}
    finally:
        a.stop()


def realtime_jitter(seconds: float = 4.0) -> dict:
    a = start_airframe("--quiet", "--fs-timeout", "10", realtime=True)
    try:
        c = a.client
        assert c.arm().result == M.MAV_RESULT_ACCEPTED
        c.actuators(0, [0.25 * 0.5 * 9.81 / 4.0] * 4, lockstep=False)
        sock = c.sock
        sock.settimeout(2.0)
        arrivals, stamps = [], []
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            data = sock.recv(65535)
            t = time.perf_counter()
            tu = _odometry_time(data)
            if tu is not None and tu > 0:
                arrivals.append(t)
                stamps.append(tu)
        arr = np.array(arrivals[25:])  # skip the start
        st = np.array(stamps[25:], dtype=float)
        dt = np.diff(arr) * 1e6
        dev = np.abs(dt - 4000.0)
        drift = (arr[-1] - arr[0]) * 1e6 - (st[-1] - st[0])
        return {"samples": int(dt.size), "mean_interval_us": float(dt.mean()),
                "p99_abs_jitter_us": float(np.percentile(dev, 99)),
                "max_abs_jitter_us": float(dev.max()),
                "median_abs_jitter_us": float(np.median(dev)),
                "wall_minus_sim_over_run_us": float(drift),
                "steps_missed": int(round((st[-1] - st[0]) / 4000.0) + 1 - st.size)}
    finally:
        a.stop()


def bench_airframe(quick: bool = False) -> dict:
    """Run both measurements, print them, return the report."""
    rts = {}
    for spin in (0.0, 300.0):
        rt = rts[f"spin_{spin:g}us"] = lockstep_round_trip(1000 if quick else 5000, spin_us=spin)
        print(f"lockstep round trip, 1 airframe, loopback, --spin-us {spin:g}, {rt['steps']} "
              f"steps: median {rt['median_us']:.1f} us, p99 {rt['p99_us']:.1f} us "
              f"(mean {rt['mean_us']:.1f}, min {rt['min_us']:.1f})", flush=True)
    j = realtime_jitter(2.0 if quick else 4.0)
    print(f"real-time pacing at 250 Hz, {j['samples']} intervals: p99 |jitter| "
          f"{j['p99_abs_jitter_us']:.0f} us, median {j['median_abs_jitter_us']:.0f} us, max "
          f"{j['max_abs_jitter_us']:.0f} us, mean interval {j['mean_interval_us']:.1f} us, "
          f"steps missed {j['steps_missed']}", flush=True)
    return {"lockstep_round_trip": rts, "realtime_pacing": j}
