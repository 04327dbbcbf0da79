"""``quadswarm airframe --backend px4``: the airframe as PX4 SITL's external simulator.

PX4 (``PX4_SYS_AUTOSTART=4100 px4 -i I``; ``px4-rc.simulator`` runs ``simulator_mavlink
start -c 4560+I``) connects over TCP to the simulator, which listens on ``4560 + I`` (PX4
retries until it is accepted; ``SimulatorMavlink::run``). On the stream both sides speak
MAVLink 2 (``protocol.px4_sim`` builds the fields in PX4's units):

* we send HEARTBEAT (MAV_TYPE_GENERIC, MAV_AUTOPILOT_INVALID) at connection and at 1 Hz of
  simulation time, one HIL_SENSOR per 4 ms step (``time_usec`` = steps x 4000 us: it sets
  PX4's clock, ``handle_message_hil_sensor``), HIL_GPS every 25th step (10 Hz) and
  HIL_STATE_QUATERNION every 5th step (50 Hz) or at the interval PX4 asks with
  MAV_CMD_SET_MESSAGE_INTERVAL (``request_hil_state_quaternion``: 5000 us -> every step);
* PX4 sends HIL_ACTUATOR_CONTROLS (``actuator_controls_from_outputs``): ``controls[i]``
  in [0, 1] on PWM_MAIN_FUNC 101.. (motor 1..), zero unless ``mode & 128``.

Lockstep (as Gazebo's and jMAVSim's ``-l`` link): until the first HIL_ACTUATOR_CONTROLS
the simulator runs freely, paced by the wall clock at one step per 4 ms; from then on each
HIL_ACTUATOR_CONTROLS steps the physics exactly once (4 ms: ``nsub`` physics sub-steps of
the configured physics rate, e.g. 4 x 1 ms at 1000 Hz, 1 x 4 ms at 250 Hz) and is answered
by the next HIL_SENSOR (+ HIL_GPS / HIL_STATE_QUATERNION when due). A refused control
message (NaN, infinite, outside [0, 1]) is counted, the last valid thrusts are held and the
step is still taken: PX4 only sends its next controls after the next HIL_SENSOR.

One PX4 at a time: a connection while one is served is closed (counted). After a
disconnect the next connection starts from the initial state (landed at the origin by
default), time 0, free running. Crashes (ground contact too fast or tilted, non-finite
state) rest the vehicle until the next connection, as in ``ardupilot_backend``. PX4's own
UDP ports (14580+I, 18570+I...) are not bound. Every refusal is counted (``COUNTERS``).
"""

from __future__ import annotations

import json
import logging
import math
import select
import socket
import time

import numpy as np
from pymavlink.dialects.v20 import common as mav2

from protocol import px4_sim as ps
from sitl.vehicle.backend_run import serve_until_signal
from sitl.vehicle.config import AirframeConfig
from sitl.vehicle.physics import GROUND_CONTACT, NONFINITE, Body

log = logging.getLogger("quadswarm.airframe")

STEP_S = ps.SENSOR_PERIOD_US * 1e-6
GPS_EVERY = 25  # 10 Hz
STATE_EVERY_DEFAULT = 5  # 50 Hz
HEARTBEAT_EVERY = 250  # 1 Hz
SIM_COMPONENT = 1
RECV_BYTES = 65536
SEND_TIMEOUT_S = 2.0
COUNTERS = ("connections", "disconnects", "resets", "peers_refused", "rx_msgs",
            "rx_controls", "rx_controls_refused", "rx_bad", "rx_heartbeat", "rx_commands",
            "rx_other", "steps", "tx_sensor", "tx_gps", "tx_state", "tx_heartbeat",
            "tx_error", "crashes", "lockstep_starts", "late_ticks")
LOGGED = 10


class Px4Airframe:
    """One airframe behind PX4's simulator link; single-threaded, no sockets: feed it the
    received bytes (:meth:`on_bytes`), take the bytes to send."""

    def __init__(self, cfg: AirframeConfig) -> None:
        self.cfg = cfg
        self.counters = dict.fromkeys(COUNTERS, 0)
        self.geo = ps.LocalGeo(cfg.home)
        self.nsub = max(1, math.ceil(cfg.physics_rate_hz * STEP_S - 1e-9))
        self.noise = (float(cfg.imu_acc_std), float(cfg.imu_gyro_std))
        self.tx = mav2.MAVLink(None, srcSystem=int(cfg.sysid), srcComponent=SIM_COMPONENT)
        self._fresh()
        self.body.compile()

    def _fresh(self) -> None:
        self.body = Body(self.cfg, STEP_S / self.nsub)
        self.body.pack()
        self.rx = mav2.MAVLink(None, srcSystem=255, srcComponent=0)
        self.rx.robust_parsing = True
        self.steps = 0
        self.lockstep = False
        self.crashed = False
        self.state_every = STATE_EVERY_DEFAULT
        self.thrusts = [0.0, 0.0, 0.0, 0.0]
        self.rng = np.random.default_rng(self.cfg.seed)

    @property
    def t_s(self) -> float:
        return self.steps * STEP_S

    @property
    def t_us(self) -> int:
        return self.steps * ps.SENSOR_PERIOD_US

    def count(self, name: str, n: int = 1, why: str = "") -> None:
        self.counters[name] += n
        if why and self.counters[name] <= LOGGED:
            log.warning("%s (%s #%d)", why, name, self.counters[name])

    # -- connection ----------------------------------------------------------------------
    def on_connect(self) -> bytes:
        """A new PX4: the initial state at time 0, free running; returns a HEARTBEAT."""
        if self.counters["connections"]:
            self.count("resets")
            log.info("new connection: reset to the initial state")
        self.counters["connections"] += 1
        self._fresh()
        return self.heartbeat()

    def on_disconnect(self) -> None:
        self.count("disconnects")
        log.info("PX4 disconnected at t=%.3f s", self.t_s)

    # -- input -----------------------------------------------------------------------------
    def on_bytes(self, data: bytes) -> bytes:
        """Parse a chunk of the stream; returns what to send (lockstep answers)."""
        out = bytearray()
        try:
            msgs = self.rx.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises on some malformed frames
            self.count("rx_bad", why=f"unparsable bytes: {exc}")
            return bytes(out)
        for m in msgs:
            out += self.on_message(m)
        return bytes(out)

    def on_message(self, m) -> bytes:
        t = m.get_type()
        if t == "BAD_DATA":
            self.count("rx_bad", why=f"bad data: {getattr(m, 'reason', '?')}")
            return b""
        self.counters["rx_msgs"] += 1
        if t == "HIL_ACTUATOR_CONTROLS":
            return self.on_controls(m)
        if t == "HEARTBEAT":
            self.counters["rx_heartbeat"] += 1
        elif t == "COMMAND_LONG":
            self.counters["rx_commands"] += 1
            if (m.command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL
                    and int(round(m.param1)) == mav2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION):
                self.set_state_interval(m.param2)
        else:
            self.counters["rx_other"] += 1
        return b""

    def set_state_interval(self, interval_us: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL for HIL_STATE_QUATERNION: > 0 us, -1 off, 0 default."""
        if not math.isfinite(interval_us):
            return
        if interval_us < 0:
            self.state_every = 0
        elif interval_us == 0:
            self.state_every = STATE_EVERY_DEFAULT
        else:
            self.state_every = max(1, round(interval_us / ps.SENSOR_PERIOD_US))

    def on_controls(self, m) -> bytes:
        self.counters["rx_controls"] += 1
        thrusts = ps.actuator_controls_to_thrusts(m.controls, m.mode, self.body.fmax,
                                                  self.cfg.motor_map)
        if thrusts is None:
            self.count("rx_controls_refused",
                       why=f"refused controls {list(m.controls[:4])}: holding the last thrusts")
        else:
            self.thrusts = thrusts
        if not self.lockstep:
            self.lockstep = True
            self.counters["lockstep_starts"] += 1
            log.info("first HIL_ACTUATOR_CONTROLS at t=%.3f s: lockstep", self.t_s)
        return self.step()

    # -- one step --------------------------------------------------------------------------
    def step(self) -> bytes:
        """One 4 ms step under the held thrusts; returns the messages it produces."""
        body = self.body
        if not self.crashed:
            body.command(self.thrusts)
            outcome = body.advance(self.nsub)
            if outcome in (GROUND_CONTACT, NONFINITE):
                self.crashed = True
                self.count("crashes")
                if outcome == NONFINITE:
                    body.hold_still()
                else:
                    body.rest_on_ground()
                log.error("crash (%s) at t=%.3f s: resting until PX4 reconnects",
                          "non-finite state" if outcome == NONFINITE else "ground contact",
                          self.t_s)
        self.steps += 1
        self.counters["steps"] += 1
        return self.messages()

    def messages(self) -> bytes:
        """HIL_SENSOR of the current state, and HIL_GPS / HIL_STATE_QUATERNION / HEARTBEAT
        when due."""
        x = self.body.X[0].tolist()
        sf = self.body.specific_force(not self.crashed)
        t_us, k = self.t_us, self.steps
        out = bytearray()
        if k % HEARTBEAT_EVERY == 0:
            out += self.heartbeat()
        out += self.tx.hil_sensor_encode(**ps.hil_sensor_fields(
            t_us, x, sf, self.geo, self.rng, self.noise)).pack(self.tx)
        self.counters["tx_sensor"] += 1
        if k % GPS_EVERY == 0:
            out += self.tx.hil_gps_encode(**ps.hil_gps_fields(t_us, x, self.geo)).pack(self.tx)
            self.counters["tx_gps"] += 1
        if self.state_every and k % self.state_every == 0:
            out += self.tx.hil_state_quaternion_encode(**ps.hil_state_quaternion_fields(
                t_us, x, sf, self.body.g, self.geo)).pack(self.tx)
            self.counters["tx_state"] += 1
        return bytes(out)

    def heartbeat(self) -> bytes:
        self.counters["tx_heartbeat"] += 1
        return self.tx.heartbeat_encode(mav2.MAV_TYPE_GENERIC, mav2.MAV_AUTOPILOT_INVALID, 0, 0,
                                        mav2.MAV_STATE_ACTIVE).pack(self.tx)

    def summary(self) -> str:
        return json.dumps({k: n for k, n in self.counters.items() if n}, sort_keys=True)


def _send(af: Px4Airframe, conn: socket.socket, data: bytes) -> bool:
    if not data:
        return True
    try:
        conn.sendall(data)
        return True
    except OSError as exc:
        af.count("tx_error", why=f"send: {exc}")
        return False


def _alive(conn: socket.socket) -> bool:
    """False when the peer has closed (EOF pending) or the socket failed."""
    timeout = conn.gettimeout()
    conn.setblocking(False)
    try:
        return conn.recv(1, socket.MSG_PEEK) != b""
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        conn.settimeout(timeout)


def serve(af: Px4Airframe, server: socket.socket) -> None:
    """Accept PX4 and run the link until Shutdown (raised by the signal handler)."""
    conn: socket.socket | None = None
    next_tick = 0.0
    while True:
        rlist = [server] if conn is None else [server, conn]
        timeout = None
        if conn is not None and not af.lockstep:
            timeout = max(0.0, next_tick - time.monotonic())
        elif conn is not None:
            timeout = 1.0
        try:
            ready, _, _ = select.select(rlist, [], [], timeout)
        except InterruptedError:
            continue
        if conn is not None and conn in ready:
            try:
                data = conn.recv(RECV_BYTES)
            except OSError:
                data = b""
            if not data:
                af.on_disconnect()
                conn.close()
                conn = None
                continue
            if not _send(af, conn, af.on_bytes(data)):
                af.on_disconnect()
                conn.close()
                conn = None
                continue
        if server in ready:
            new, addr = server.accept()
            if conn is not None and not _alive(conn):  # closed, not yet seen: the new one
                af.on_disconnect()
                conn.close()
                conn = None
            if conn is not None:
                af.count("peers_refused", why=f"refused {addr}: one PX4 at a time")
                new.close()
            else:
                conn = new
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                conn.settimeout(SEND_TIMEOUT_S)
                log.info("PX4 connected from %s", addr)
                if not _send(af, conn, af.on_connect()):
                    af.on_disconnect()
                    conn.close()
                    conn = None
                    continue
                next_tick = time.monotonic() + STEP_S
        if conn is None:
            continue
        if not af.lockstep and time.monotonic() >= next_tick:
            next_tick += STEP_S
            now = time.monotonic()
            if now - next_tick > 0.1:  # far behind (suspended, overloaded): resync
                af.count("late_ticks")
                next_tick = now + STEP_S
            if not _send(af, conn, af.step()):
                af.on_disconnect()
                conn.close()
                conn = None


def run_px4(cfg: AirframeConfig, port: int | None = None) -> int:
    """Listen on ``cfg.bind_host``: ``port`` (default ``4560 + instance``; 0: any free
    port), print the ready line, serve until SIGINT / SIGTERM; exit 0. OSError when the port
    is out of range or taken (the CLI exits 2 with the reason)."""
    try:
        port = ps.sim_port(cfg.instance) if port is None else int(port)
    except ValueError as exc:
        raise OSError(str(exc)) from exc
    if not 0 <= port <= 65535:
        raise OSError(f"--sim-port {port}: need 0..65535")
    af = Px4Airframe(cfg)
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind((cfg.bind_host, port))
        server.listen(2)
    except OSError:
        server.close()
        raise
    return serve_until_signal("px4", cfg, af, server, serve,
                              f"physics {cfg.physics_rate_hz:g} Hz, {af.nsub} sub-steps per 4 ms")


__all__ = ["COUNTERS", "GPS_EVERY", "Px4Airframe", "STATE_EVERY_DEFAULT", "run_px4", "serve"]
