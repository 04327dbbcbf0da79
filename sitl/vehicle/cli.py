"""The vehicle process: its explicit options, their configuration, and the run.

Run it as ``quadswarm airframe --instance I --scenario FILE [--ground-host H] [--gcs]
[--realtime] [--signing-key-file F] [--base-port B] [--quiet]``, or with ``--instances
0-11`` for several vehicles in one process (``sitl.vehicle.host``) (``ground.ops.vehicle``
turns the scenario's aircraft ``I + 1`` into the base configuration; the options here
override single values: ``--mass``, ``--inertia``, ``--fmax``, ``--position``,
``--euler-deg``...). On start it prints one line to stdout,
``quadswarm-airframe ready instance=.. sysid=.. local=HOST:PORT remote=HOST:PORT ...``,
and runs until SIGINT / SIGTERM.

Ports and ids (``protocol/ports.py``): PX4 SITL's numbers for instances 0-9 (local UDP
``14580 + I`` -> ``14540 + I`` on the ground host; ``--gcs`` adds ``18570 + I`` -> ``14550``),
``25000 + I`` -> ``20000 + I`` from instance 10, ``--base-port B``: ``B + 5000 + I`` ->
``B + I``; system id ``I + 1``, component 1. Telemetry streams go to the configured remote
and, with signing, to every peer that sent a correctly signed frame; without signing any
other sender gets only the answers to its requests (no amplification).

Rotor map: rotors numbered as in (3) of the paper (1 front, 2 right, 3 back, 4 left);
``HIL_ACTUATOR_CONTROLS.controls[i - 1]`` drives rotor ``i`` unless ``--motor-map a,b,c,d``
names other channels.

Signing: a 32-byte key as a file (``--signing-key-file F`` or ``QUADSWARM_SIGNING_KEY_FILE``;
raw, 64 hex digits or base64) or as ``QUADSWARM_SIGNING_KEY``. The vehicle then signs what
it sends and acts only on correctly signed, fresh frames (``protocol.signing``); the
streams' last timestamps are kept across restarts in ``--signing-state FILE`` (default:
``sitl.vehicle.signing_state``; ``off``: not kept), so a replay after a restart fails.
Every physical value and rate is checked against the parameter table (``protocol.params``)
as a PARAM_SET would be: a bad option exits 2 with the reason.

Frames, units, messages, commands and parameters: ``docs/protocol.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import sys
from collections.abc import Callable

import numpy as np

from protocol import mavlink as pm
from protocol import ports
from protocol.signing import (
    SIGNING_KEY_ENV,
    SIGNING_KEY_FILE_ENV,
    SigningKeyError,
    load_signing_key,
)
from sitl.model.quaternion import euler_from_quat, quat_from_euler
from sitl.model.state import POS, QUAT, STATE_SIZE
from sitl.vehicle.config import (
    PERSONALITIES,
    STATUS_REPORT_S,
    AirframeConfig,
    check_config,
    default,
)
from sitl.vehicle.loop import EventLoop, stopped_by_signals
from sitl.vehicle.sched import SCHED_CHOICES, set_scheduling
from sitl.vehicle.signing_state import default_state_path
from sitl.vehicle.vehicle import Airframe

log = logging.getLogger("quadswarm.airframe")


def _floats(n: int) -> Callable[[str], list[float]]:
    def parse(text: str) -> list[float]:
        vals = [float(v) for v in text.split(",")]
        if len(vals) != n or not all(math.isfinite(v) for v in vals):
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated finite numbers")
        return vals
    return parse


#: ``--start``: the initial state as configured, or landed below it
START_CHOICES = ("scenario", "landed")


def landed_below(x0: np.ndarray) -> np.ndarray:
    """The state on the ground below ``x0``: position (x0, y0, 0), level with the yaw of
    ``x0``'s attitude (paper (5)), zero velocity and body rates. A stock autopilot (PX4,
    ArduPilot) must start landed and take off itself, where the scenario puts the aircraft
    in the air."""
    x = np.asarray(x0, dtype=float)
    yaw = float(euler_from_quat(np.ascontiguousarray(x[QUAT]))[2])
    out = np.zeros(STATE_SIZE)
    out[0:2] = x[0:2]
    out[QUAT] = quat_from_euler(0.0, 0.0, yaw)
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The vehicle's options (no scenario: see ``ground.ops.vehicle``)."""
    p.add_argument("--instance", type=int, default=0, help="instance I: sysid I+1, PX4 ports")
    p.add_argument("--instances", default=None, metavar="LIST",
                   help="several vehicles in this one process, e.g. 0-11 or 0,3,5-7 (each "
                        "the vehicle --instance I would be: its ports, sysid, parameters, "
                        "signing; one ready line each; --backend mavlink only; replaces "
                        "--instance; see sitl.vehicle.host)")
    p.add_argument("--sysid", type=int, default=None, help="MAVLink system id (default I+1)")
    p.add_argument("--ground-host", default=ports.DEFAULT_GROUND_HOST,
                   help="host of the ground agent (telemetry target)")
    p.add_argument("--bind-host", default=ports.DEFAULT_BIND_HOST)
    p.add_argument("--local-port", type=int, default=None, help="0: any free port")
    p.add_argument("--remote-port", type=int, default=None, help="0: no default remote")
    p.add_argument("--base-port", type=int, default=None,
                   help=f"remote B+I, local B+{ports.BASE_LOCAL_OFFSET}+I for every instance")
    p.add_argument("--gcs", action="store_true", help="also a GCS link 18570+I -> 14550")
    p.add_argument("--gcs-host", default=ports.DEFAULT_GROUND_HOST)
    p.add_argument("--gcs-local-port", type=int, default=None)
    p.add_argument("--gcs-remote-port", type=int, default=None)
    p.add_argument("--realtime", action="store_true", help="wall-clock pacing (no lockstep)")
    p.add_argument("--signing-key-file", default=None,
                   help="32-byte signing key (raw, hex or base64); also "
                        f"${SIGNING_KEY_FILE_ENV} or ${SIGNING_KEY_ENV}")
    p.add_argument("--signing-state", default=None, metavar="FILE|off",
                   help="signing replay state file (last timestamps, kept across restarts; "
                        "default next to the key file or under $XDG_STATE_HOME/quadswarm)")
    p.add_argument("--home", type=_floats(3), default=None, metavar="LAT,LON,ALT")
    p.add_argument("--motor-map", default=None, metavar="A,B,C,D",
                   help="control channel of paper rotors 1..4 (default 0,1,2,3)")
    p.add_argument("--fs-timeout", type=float, default=default("QS_FS_TIMEOUT"), metavar="S")
    p.add_argument("--fs-action", choices=["cut", "hover"],
                   default="hover" if default("QS_FS_ACTION") == 1 else "cut")
    p.add_argument("--resend-ms", type=float, default=default("QS_RESEND_MS"))
    p.add_argument("--imu-noise", type=_floats(2), default=None, metavar="ACC_STD,GYRO_STD")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--spin-us", type=float, default=0.0,
                   help="lockstep: busy-poll (yielding the CPU) this long for the next command "
                        "after each step (faster lockstep, CPU kept busy; 0: always block)")
    p.add_argument("--sched", choices=SCHED_CHOICES, default="auto",
                   help="CPU scheduling policy (Linux): auto = batch in lockstep, normal in "
                        "real time (see sitl.vehicle.sched)")
    p.add_argument("--report-s", type=float, default=STATUS_REPORT_S,
                   help="period of the dropped-input STATUSTEXT")
    g = p.add_argument_group("explicit parameters (override the scenario's)")
    g.add_argument("--mass", type=float)
    g.add_argument("--inertia", type=_floats(3), metavar="IXX,IYY,IZZ")
    g.add_argument("--arm-length", type=float)
    g.add_argument("--yaw-coefficient", type=float)
    g.add_argument("--fmax", type=float)
    g.add_argument("--fmin", type=float)
    g.add_argument("--reversible", type=int, choices=[0, 1], default=None)
    g.add_argument("--motor-tau", type=float)
    g.add_argument("--position", type=_floats(3), metavar="X,Y,Z", help="paper frame, m")
    g.add_argument("--euler-deg", type=_floats(3), metavar="ROLL,PITCH,YAW", help="paper (5)")
    p.add_argument("--start", choices=START_CHOICES, default="scenario",
                   help="scenario: the initial state as given (default); landed: on the ground "
                        "below it (x0, y0, z = 0), level, the initial yaw, at rest (a stock "
                        "autopilot takes off itself: docs/autopilot-in-the-loop.md)")
    g.add_argument("--physics-rate", type=float)
    g.add_argument("--control-rate", type=float)
    g.add_argument("--gravity", type=float)
    p.add_argument("--personality", choices=PERSONALITIES, default="px4",
                   help="px4: a PX4 vehicle with its onboard autopilot (default); generic: "
                   "rotor thrusts only, MAV_AUTOPILOT_GENERIC")
    p.add_argument("--backend", choices=["mavlink", "ardupilot", "px4"], default="mavlink",
                   help="mavlink: the PX4-style MAVLink vehicle (default); ardupilot: the "
                   "physics behind ArduPilot SITL's JSON interface (docs/ardupilot.md); px4: "
                   "PX4 SITL's external simulator on TCP 4560+I (docs/px4-sitl.md)")
    p.add_argument("--json-port", type=int, default=None,
                   help="--backend ardupilot: UDP port (default 9002+10*I; 0: any free port)")
    p.add_argument("--sim-port", type=int, default=None,
                   help="--backend px4: TCP port (default 4560+I; 0: any free port)")
    p.add_argument("--quiet", action="store_true", help="log errors only")
    p.add_argument("--log-file", default=None, help="also log to this file")


def check_spin(spin_us: float) -> None:
    if not (math.isfinite(spin_us) and spin_us >= 0.0):
        raise ValueError(f"--spin-us {spin_us}: need a finite number >= 0")


def _signing_state(a: argparse.Namespace, key: bytes | None, sysid: int) -> str | None:
    """The signing replay state file (``sitl.vehicle.signing_state``; None: not kept)."""
    if key is None or a.signing_state == "off":
        return None
    if a.signing_state:
        return a.signing_state
    key_file = a.signing_key_file or os.environ.get(SIGNING_KEY_FILE_ENV)
    return str(default_state_path(key_file, key, sysid))


def _given(value, otherwise):
    return otherwise if value is None else value


def config_from_args(a: argparse.Namespace, base: AirframeConfig | None = None) -> AirframeConfig:
    """The configuration of the options ``a`` over ``base`` (physical values, initial state,
    rates, label; default: the stand-alone vehicle's), checked (``check_config``)."""
    check_spin(a.spin_us)
    base = AirframeConfig() if base is None else base
    plan = ports.PortPlan(base_port=a.base_port)
    x0 = np.array(base.initial_state, dtype=float)
    if a.position is not None:
        x0[POS] = a.position
    if a.euler_deg is not None:
        r = np.radians(a.euler_deg)
        x0[QUAT] = quat_from_euler(r[0], r[1], r[2])
    if getattr(a, "start", "scenario") == "landed":
        x0 = landed_below(x0)
    noise = a.imu_noise or (0.0, 0.0)
    i = a.instance
    key = load_signing_key(a.signing_key_file)
    sysid = _given(a.sysid, ports.system_id(i))
    cfg = dataclasses.replace(
        base,
        instance=i,
        sysid=sysid,
        bind_host=a.bind_host,
        local_port=_given(a.local_port, plan.offboard_local(i)),
        remote_host=a.ground_host,
        remote_port=_given(a.remote_port, plan.offboard_remote(i)),
        gcs=a.gcs, gcs_remote_host=a.gcs_host,
        gcs_local_port=_given(a.gcs_local_port, plan.gcs_local(i)),
        gcs_remote_port=_given(a.gcs_remote_port, plan.gcs_remote(i)),
        lockstep=not a.realtime,
        mass_kg=_given(a.mass, base.mass_kg),
        inertia_kg_m2=(np.diag(a.inertia) if a.inertia is not None
                       else np.array(base.inertia_kg_m2, dtype=float)),
        arm_length_m=_given(a.arm_length, base.arm_length_m),
        yaw_coefficient_m=_given(a.yaw_coefficient, base.yaw_coefficient_m),
        rotor_thrust_max_n=_given(a.fmax, base.rotor_thrust_max_n),
        rotor_thrust_min_n=_given(a.fmin, base.rotor_thrust_min_n),
        reversible=base.reversible if a.reversible is None else bool(a.reversible),
        motor_time_constant_s=_given(a.motor_tau, base.motor_time_constant_s),
        g_m_s2=_given(a.gravity, base.g_m_s2),
        physics_rate_hz=_given(a.physics_rate, base.physics_rate_hz),
        control_rate_hz=_given(a.control_rate, base.control_rate_hz),
        initial_state=x0,
        home=tuple(a.home) if a.home is not None else pm.DEFAULT_HOME,
        fs_timeout_s=a.fs_timeout,
        fs_action=1 if a.fs_action == "hover" else 0,
        resend_ms=a.resend_ms,
        imu_acc_std=noise[0], imu_gyro_std=noise[1], seed=a.seed,
        motor_map=pm.parse_motor_map(a.motor_map),
        signing_key=key,
        signing_state_path=_signing_state(a, key, sysid),
        report_s=a.report_s,
        spin_us=a.spin_us,
        sched=a.sched,
        personality=a.personality,
    )
    check_config(cfg)
    return cfg


#: the loggers of a vehicle process: its own and its links' (protocol.link)
VEHICLE_LOGGERS = ("quadswarm.airframe", "quadswarm.link")


def setup_logging(quiet: bool, log_file: str | None) -> None:
    """Errors (or everything but debug) to stderr, everything to ``log_file`` if given."""
    fmt = logging.Formatter("%(asctime)s airframe %(levelname)s %(message)s")
    h = logging.StreamHandler(sys.stderr)
    h.setLevel(logging.ERROR if quiet else logging.INFO)
    h.setFormatter(fmt)
    handlers: list[logging.Handler] = [h]
    if log_file:
        fh = logging.FileHandler(log_file)
        fh.setFormatter(fmt)
        handlers.append(fh)
    for name in VEHICLE_LOGGERS:
        lg = logging.getLogger(name)
        lg.handlers.clear()
        lg.setLevel(logging.INFO)
        lg.propagate = False
        for hd in handlers:
            lg.addHandler(hd)


def run(cfg: AirframeConfig, backend: str = "mavlink", json_port: int | None = None,
        sim_port: int | None = None) -> int:
    """Open the sockets, print the ready line, run until SIGINT/SIGTERM (``backend``
    "ardupilot": ``sitl.vehicle.ardupilot_backend`` on ``json_port``; "px4":
    ``sitl.vehicle.px4_backend`` on ``sim_port``)."""
    if backend == "ardupilot":
        from sitl.vehicle.ardupilot_backend import run_ardupilot

        return run_ardupilot(cfg, json_port)
    if backend == "px4":
        from sitl.vehicle.px4_backend import run_px4

        return run_px4(cfg, sim_port)
    af = Airframe(cfg)
    af.open()
    af.sched = set_scheduling(cfg.sched, cfg.lockstep)
    loop = EventLoop(af)
    try:
        with stopped_by_signals():
            print(af.ready_line(), flush=True)
            log.info("%s (%s)", af.ready_line(), cfg.label)
            loop.run()
    finally:
        af.close()
        log.info("%s", af.summary())
    return 0


def host_refusal(a: argparse.Namespace) -> str | None:
    """Why ``--instances`` refuses the other options given (None: accepted): options that
    name one vehicle's own port, id or file cannot be shared by several."""
    backend = getattr(a, "backend", "mavlink")
    if backend != "mavlink":
        return (f"--instances hosts MAVLink vehicles only (--backend mavlink): not with "
                f"--backend {backend} (run one process per instance)")
    for flag, value in (("--sysid", a.sysid), ("--gcs-local-port", a.gcs_local_port),
                        ("--aircraft", getattr(a, "aircraft", None))):
        if value is not None:
            return f"--instances: {flag} names one vehicle's own value: not with --instances"
    for flag, value in (("--local-port", a.local_port), ("--remote-port", a.remote_port)):
        if value not in (None, 0):
            return (f"--instances: {flag} {value} names one vehicle's port (0 is allowed); "
                    "use --base-port for a port scheme")
    if a.signing_state not in (None, "off") and "{sysid}" not in a.signing_state:
        return ("--instances: --signing-state FILE would be shared by every vehicle: give "
                "'off' or a name with {sysid} in it (one file per vehicle)")
    return None


def _instance_args(a: argparse.Namespace, instance: int) -> argparse.Namespace:
    """The options of hosted vehicle ``instance``: those of ``--instance I``."""
    ns = argparse.Namespace(**vars(a))
    ns.instance = instance
    ns.instances = None
    if a.signing_state not in (None, "off"):
        sysid = ports.system_id(instance)
        ns.signing_state = a.signing_state.replace("{sysid}", str(sysid))
    return ns


def host_configs_from_args(a: argparse.Namespace,
                           base: Callable[[argparse.Namespace], AirframeConfig] | None = None
                           ) -> list[AirframeConfig]:
    """The configuration of every vehicle of ``--instances`` (ValueError for a bad list or
    an option the host refuses, :func:`host_refusal`)."""
    from sitl.vehicle.host import parse_instances

    instances = parse_instances(a.instances)
    why = host_refusal(a)
    if why is not None:
        raise ValueError(why)
    cfgs = []
    for i in instances:
        ns = _instance_args(a, i)
        cfgs.append(config_from_args(ns, base(ns) if base is not None else None))
    return cfgs


def _run_host_from_args(a: argparse.Namespace,
                        base: Callable[[argparse.Namespace], AirframeConfig] | None) -> int:
    from sitl.vehicle.host import run_host

    try:
        check_spin(a.spin_us)
        cfgs = host_configs_from_args(a, base)
    except (ValueError, SigningKeyError, OSError) as exc:
        print(f"quadswarm airframe: {exc}", file=sys.stderr)
        return 2
    try:
        return run_host(cfgs)
    except OSError as exc:
        print(f"quadswarm airframe: {exc}", file=sys.stderr)
        return 2


def run_from_args(a: argparse.Namespace,
                  base: Callable[[argparse.Namespace], AirframeConfig] | None = None) -> int:
    """``quadswarm airframe``: log set-up, the configuration (``base(a)`` under the options),
    the run; a bad option, key or base configuration exits 2 with the reason. With
    ``--instances`` every listed vehicle in this process (``sitl.vehicle.host``)."""
    setup_logging(a.quiet, a.log_file)
    if getattr(a, "instances", None):
        return _run_host_from_args(a, base)
    try:
        check_spin(a.spin_us)
        cfg = config_from_args(a, base(a) if base is not None else None)
    except (ValueError, SigningKeyError, OSError) as exc:
        print(f"quadswarm airframe: {exc}", file=sys.stderr)
        return 2
    try:
        return run(cfg, getattr(a, "backend", "mavlink"), getattr(a, "json_port", None),
                   getattr(a, "sim_port", None))
    except OSError as exc:
        print(f"quadswarm airframe: {exc}", file=sys.stderr)
        return 2


__all__ = ["START_CHOICES", "add_arguments", "config_from_args", "host_configs_from_args",
           "host_refusal", "landed_below", "run", "run_from_args", "setup_logging"]
