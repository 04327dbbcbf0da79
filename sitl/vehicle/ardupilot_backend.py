"""``quadswarm airframe --backend ardupilot``: the airframe as ArduPilot SITL's JSON simulator.

ArduPilot (``sim_vehicle.py --model JSON:127.0.0.1``, ``libraries/SITL/SIM_JSON.cpp``) is
the autopilot and the clock: it sends a servo packet per frame to UDP ``9002 + 10 * I``
and waits for the answer (lockstep). Each new frame steps our physics (``physics.Body``) by
``1 / frame_rate`` and is answered with one JSON record (``protocol.ardupilot_json``) to the
sender's address. As ``libraries/SITL/examples/JSON/pybullet/robot.py`` does: a
``frame_count`` lower than the last one means ArduPilot restarted (the vehicle is reset to
its initial state, time 0); a jump forward counts the lost frames and steps once; a repeated
``frame_count`` (ArduPilot re-sends after 1 s without an answer) is answered again without
stepping.

Motors: ArduCopter QUAD PLUS (FRAME_CLASS 1, FRAME_TYPE 0; ``AP_MotorsMatrix.cpp``): motor 1
right (90 deg, CCW), 2 left (-90 deg, CCW), 3 front (0 deg, CW), 4 back (180 deg, CW) on
SERVO1..4 (functions 33..36). Our rotors (paper (3)): 1 front, 2 right, 3 back, 4 left, so
rotor i takes channel ``ROTOR_CHANNELS[i - 1]``; thrust = ``pwm_to_unit(pwm) * fmax``. In
(3) the front/back rotors' drag torque is -E f (they spin counter-clockwise seen from
above) while ArduPilot's "+" spins them clockwise, so this airframe's yaw coefficient is
negated (``YAW_SIGN``): ArduPilot's yaw mixing then turns the vehicle the way it expects.

Physics step: ``nsub = ceil(physics_rate / frame_rate)`` sub-steps of ``1 / (frame_rate *
nsub)`` per frame: exactly the configured physics step when the frame rate divides the
physics rate (e.g. 1000 Hz physics, 500 Hz frames), a slightly shorter one otherwise (e.g.
ArduPilot's default SIM_RATE_HZ 1200 at 1000 Hz physics: one step of 1/1200 s). Frame rates
outside [RATE_MIN_HZ, RATE_MAX_HZ] are dropped and counted. The vehicle starts as configured
(landed at the origin by default: the ground carries it until the rotors lift it); ground
contact too fast or too tilted, or a non-finite state, is a crash: the vehicle rests and is
reported still until ArduPilot restarts. Every refusal is counted (``COUNTERS``).
"""

from __future__ import annotations

import json
import logging
import math
import socket

from protocol import ardupilot_json as aj
from sitl.vehicle.backend_run import serve_until_signal
from sitl.vehicle.config import AirframeConfig
from sitl.vehicle.physics import GROUND_CONTACT, NONFINITE, Body

log = logging.getLogger("quadswarm.airframe")

#: SERVO channel (0-based) of paper rotors 1 front, 2 right, 3 back, 4 left (module doc)
ROTOR_CHANNELS = (2, 0, 3, 1)
YAW_SIGN = -1.0
RATE_MIN_HZ = 50
RATE_MAX_HZ = 2000
RECV_BYTES = 65536
COUNTERS = ("rx_ok", "rx_size", "rx_magic", "rx_rate", "rx_dup", "rx_lost", "resets",
            "rate_changes", "peer_changes", "crashes", "tx_nonfinite", "tx_error")
LOGGED = 10  # the first few of each refusal are logged, all are counted


class ArduPilotAirframe:
    """One airframe behind ArduPilot's JSON interface; single-threaded, no sockets."""

    def __init__(self, cfg: AirframeConfig) -> None:
        self.cfg = cfg
        self.counters = dict.fromkeys(COUNTERS, 0)
        self.body = self._new_body()
        self.body.compile()
        self.frame_rate = 0
        self.nsub = 1
        self.last_frame = -1
        self.peer: tuple[str, int] | None = None
        self.last_reply: bytes | None = None
        self.t_base = 0.0  # time at the last frame-rate change
        self.frames_at_rate = 0  # frames stepped since then
        self.crashed = False

    def _new_body(self) -> Body:
        body = Body(self.cfg, 1.0 / self.cfg.physics_rate_hz)
        body.E[0] = YAW_SIGN * float(self.cfg.yaw_coefficient_m)
        body.pack()
        return body

    @property
    def t_s(self) -> float:
        """Physics time: ``frames / frame_rate`` since the last rate change (no drift)."""
        if self.frame_rate == 0:
            return self.t_base
        return self.t_base + self.frames_at_rate / self.frame_rate

    def count(self, name: str, n: int = 1, why: str = "") -> None:
        self.counters[name] += n
        if why and self.counters[name] <= LOGGED:
            log.warning("%s (%s #%d)", why, name, self.counters[name])

    def reset(self, why: str) -> None:
        """Back to the initial state at time 0 (ArduPilot restarted)."""
        self.count("resets")
        log.info("reset to the initial state: %s", why)
        self.body = self._new_body()
        self.last_frame = -1
        self.last_reply = None
        self.t_base, self.frames_at_rate, self.frame_rate = 0.0, 0, 0
        self.crashed = False

    def set_rate(self, rate: int) -> None:
        if self.frame_rate:
            self.count("rate_changes", why=f"frame rate {self.frame_rate} -> {rate} Hz")
        self.t_base, self.frames_at_rate = self.t_s, 0
        self.frame_rate = rate
        self.nsub = max(1, math.ceil(self.cfg.physics_rate_hz / rate - 1e-9))
        self.body.dt = 1.0 / (rate * self.nsub)
        self.body.pack()

    # -- one datagram ------------------------------------------------------------------
    def on_datagram(self, data: bytes, addr: tuple[str, int]) -> bytes | None:
        """The answer to one datagram, or None when it is dropped (and counted)."""
        try:
            pkt = aj.parse_servo_packet(data)
        except aj.ServoPacketError as exc:
            self.count("rx_" + exc.reason, why=f"dropped from {addr}: {exc}")
            return None
        if not RATE_MIN_HZ <= pkt.frame_rate <= RATE_MAX_HZ:
            self.count("rx_rate", why=f"dropped: frame rate {pkt.frame_rate} Hz outside "
                       f"[{RATE_MIN_HZ}, {RATE_MAX_HZ}]")
            return None
        if addr != self.peer:
            if self.peer is not None:
                self.count("peer_changes", why=f"peer {self.peer} -> {addr}")
                if pkt.frame_count <= self.last_frame:  # another ArduPilot, from 0 again
                    self.reset(f"new peer {addr} at frame {pkt.frame_count}")
            self.peer = addr
        if pkt.frame_count < self.last_frame:
            self.reset(f"frame_count {self.last_frame} -> {pkt.frame_count}")
        elif pkt.frame_count == self.last_frame and self.last_reply is not None:
            self.count("rx_dup")
            self.counters["rx_ok"] += 1
            return self.last_reply  # ArduPilot's re-send: the same answer, no step
        elif self.last_frame >= 0 and pkt.frame_count > self.last_frame + 1:
            lost = pkt.frame_count - self.last_frame - 1
            self.count("rx_lost", lost, why=f"{lost} frames lost before {pkt.frame_count}")
        if pkt.frame_rate != self.frame_rate:
            self.set_rate(pkt.frame_rate)
        self.step(pkt.pwm)
        self.last_frame = pkt.frame_count
        self.counters["rx_ok"] += 1
        reply = self.record()
        self.last_reply = reply
        return reply

    def step(self, pwm) -> None:
        """One frame: the four motors' thrusts held over ``nsub`` physics steps."""
        body = self.body
        self.frames_at_rate += 1
        if self.crashed:
            return
        body.command([aj.pwm_to_unit(pwm[c]) * body.fmax for c in ROTOR_CHANNELS])
        outcome = body.advance(self.nsub)
        if outcome in (GROUND_CONTACT, NONFINITE):
            self.crashed = True
            self.count("crashes")
            if outcome == NONFINITE:
                body.hold_still()
            else:
                body.rest_on_ground()
            log.error("crash (%s) at t=%.3f s: resting until ArduPilot restarts",
                      "non-finite state" if outcome == NONFINITE else "ground contact", self.t_s)

    def record(self) -> bytes | None:
        x = self.body.X[0]
        try:
            return aj.state_record(self.t_s, x, self.body.specific_force(not self.crashed))
        except ValueError as exc:  # never write NaN: say nothing rather than garbage
            self.count("tx_nonfinite", why=f"not sent: {exc}")
            return None

    def summary(self) -> str:
        return json.dumps({k: n for k, n in self.counters.items() if n}, sort_keys=True)


def serve(af: ArduPilotAirframe, sock: socket.socket) -> None:
    """Answer datagrams until Shutdown (raised by the signal handler)."""
    while True:
        try:
            data, addr = sock.recvfrom(RECV_BYTES)
        except (BlockingIOError, InterruptedError):
            continue
        except ConnectionError:  # an ICMP error of an earlier send on some systems
            continue
        reply = af.on_datagram(data, addr)
        if reply is None:
            continue
        try:
            sock.sendto(reply, addr)
        except OSError as exc:
            af.count("tx_error", why=f"send to {addr}: {exc}")


def run_ardupilot(cfg: AirframeConfig, port: int | None = None) -> int:
    """Bind ``cfg.bind_host``: ``port`` (default ``9002 + 10 * instance``; 0: any free port),
    print the ready line, serve until SIGINT / SIGTERM; exit 0. OSError when the port is
    out of range or taken (the CLI exits 2 with the reason)."""
    try:
        port = aj.json_port(cfg.instance) if port is None else int(port)
    except ValueError as exc:
        raise OSError(str(exc)) from exc
    if not 0 <= port <= 65535:
        raise OSError(f"--json-port {port}: need 0..65535")
    af = ArduPilotAirframe(cfg)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((cfg.bind_host, port))
    except OSError:
        sock.close()
        raise
    return serve_until_signal("ardupilot", cfg, af, sock, serve,
                              f"physics {cfg.physics_rate_hz:g} Hz")


__all__ = ["ArduPilotAirframe", "COUNTERS", "RATE_MAX_HZ", "RATE_MIN_HZ", "ROTOR_CHANNELS",
           "YAW_SIGN", "run_ardupilot", "serve"]
