"""``quadswarm ground``: its command-line options and the command.

The options' environment defaults (``QUADSWARM_*``) are read by the one parser of
``ground.cli``, not here.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

from ground.ops.argtypes import duration_s
from ground.service.bus import ZenohOptions, add_zenoh_arguments
from ground.service.startup import STARTUP_TIMEOUT_S
from protocol import ports
from protocol.signing import load_signing_key


def add_link_arguments(p: argparse.ArgumentParser, what: str = "") -> None:
    """``--link`` and ``--attitude-lead`` (``sim``, ``ground``, ``run``); ``what``: the
    command's own words for the attitude link, after the shared ones."""
    p.add_argument("--link", choices=["rotors", "attitude"], default="rotors",
                   help="rotors: rotor thrusts from the ground (default); attitude: stage 1 "
                        "as SET_ATTITUDE_TARGET setpoints flown by the vehicle's onboard "
                        f"autopilot in OFFBOARD{what} (docs/attitude-link.md)")
    p.add_argument("--attitude-lead", choices=["on", "off"], default="on",
                   help="--link attitude: carry the roll/pitch rate feed-forward in the "
                        "attitude sent (on, default) or send alpha_q as it is (off)")

def add_ground_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", required=True)
    p.add_argument("--aircraft", type=int, nargs="+", metavar="I", default=None,
                   help="instances (0-based) whose agents run here (default: all)")
    p.add_argument("--swarm", default="default", help="swarm name in the Zenoh key space")
    p.add_argument("--bind", default="0.0.0.0",
                   help="address the agents' MAVLink sockets bind")
    p.add_argument("--base-port", type=int, default=None,
                   help="one port scheme for all instances (protocol.ports)")
    p.add_argument("--realtime", action="store_true", help="real-time mode (no lockstep)")
    p.add_argument("--duration", type=duration_s, default=None, help="simulated seconds")
    p.add_argument("--out", type=Path, default=None, help="write log/summary/figures here")
    p.add_argument("--controller", choices=["exact", "flyable"], default=None)
    add_link_arguments(p, ", lockstep only")
    p.add_argument("--signing-key-file", default=None)
    p.add_argument("--neighbour-timeout", type=float, default=0.5, metavar="S")
    p.add_argument("--max-extrapolation", type=float, default=0.5, metavar="S",
                   help="real time: a neighbour sample further than this from the agent's "
                        "time is not used (the neighbour counts as departed until in step)")
    p.add_argument("--step-timeout", type=float, default=10.0, metavar="S",
                   help="lockstep: stop with an error naming the missing aircraft and round "
                        "when a step waits this long (wall clock)")
    p.add_argument("--startup-timeout", type=float, default=STARTUP_TIMEOUT_S, metavar="S")
    p.add_argument("--spin-us", type=float, default=0.0, metavar="US",
                   help="lockstep: busy-poll (yielding the CPU) this long for telemetry after "
                        "each command and arrival (faster lockstep, CPU kept busy; 0: block)")
    p.add_argument("--autopilot", choices=["px4", "ardupilot"], default=None,
                   help="fly stock PX4 / ArduCopter autopilots on their MAVLink ports: real "
                        "time, the autopilot's own take-off, then stage 1 as attitude "
                        "setpoints in OFFBOARD / GUIDED (docs/autopilot-in-the-loop.md)")
    p.add_argument("--telemetry-rate", type=float, default=100.0, metavar="HZ",
                   help="--autopilot: the LOCAL_POSITION_NED and ATTITUDE_QUATERNION rate "
                        "asked for (default 100)")
    p.add_argument("--quiet", action="store_true")
    add_zenoh_arguments(p)


def main_ground(args: argparse.Namespace) -> int:
    from ground.output.write import check_writable
    from ground.scenario.loader import load_scenario
    from ground.service.service import BindError
    from ground.service.startup import LinkError

    logging.basicConfig(level=logging.INFO if not args.quiet else logging.WARNING,
                        format="%(asctime)s ground %(levelname)s %(message)s")
    if args.out is not None:
        why = check_writable(args.out)  # before any work
        if why is not None:
            print(f"quadswarm ground: --out {why}", file=sys.stderr)
            return 2
    if not (math.isfinite(args.spin_us) and args.spin_us >= 0.0):
        print(f"quadswarm ground: --spin-us {args.spin_us}: need a finite number >= 0",
              file=sys.stderr)
        return 2
    for flag, value in (("--step-timeout", args.step_timeout),
                        ("--max-extrapolation", args.max_extrapolation)):
        if not (math.isfinite(value) and value > 0.0):
            print(f"quadswarm ground: {flag} {value}: need a finite number > 0",
                  file=sys.stderr)
            return 2
    scenario = load_scenario(args.scenario)
    if args.autopilot is not None:
        why = _autopilot_refusal(args, scenario)
        if why:
            print(f"quadswarm ground: --autopilot {args.autopilot}: {why}", file=sys.stderr)
            return 2
    elif args.link == "attitude":
        if args.realtime:
            print("quadswarm ground: --link attitude is lockstep only (not with --realtime)",
                  file=sys.stderr)
            return 2
        if (args.controller or scenario.controller) != "flyable":
            print("quadswarm ground: --link attitude flies the flyable controller's stage 1 "
                  "(not --controller exact)", file=sys.stderr)
            return 2
    instances = args.aircraft if args.aircraft else list(range(scenario.n_aircraft))
    bad = [i for i in instances if not 0 <= i < scenario.n_aircraft]
    if bad:
        print(f"quadswarm ground: instances {bad} not in the scenario's "
              f"0..{scenario.n_aircraft - 1}", file=sys.stderr)
        return 2
    key = load_signing_key(args.signing_key_file)
    plan = ports.PortPlan(base_port=args.base_port) if args.base_port else ports.DEFAULT_PORTS
    try:
        svc = _service(args, scenario, instances, key, plan)
    except BindError as exc:
        print(f"quadswarm ground: {exc} (another run on these ports? --base-port moves them)",
              file=sys.stderr)
        return 2
    try:
        summary = svc.run()
    except LinkError as exc:
        print(f"quadswarm ground: {exc}", file=sys.stderr)
        return 3
    finally:
        svc.close()
    if svc.stalled:
        print(f"quadswarm ground: {svc.stalled}", file=sys.stderr)
    print(json.dumps({k: summary.get(k) for k in (
        "scenario", "mode", "completed", "stop_reason", "min_separation_m",
        "final_position_error_m", "command_latency_us", "wall_time_s")}, default=str))
    return 0 if summary.get("completed") else 4


def _service(args: argparse.Namespace, scenario, instances: list[int], key: bytes | None,
             plan: ports.PortPlan):
    from ground.service.service import GroundService

    return GroundService(scenario, instances, swarm=args.swarm,
                         zenoh=ZenohOptions.from_args(args), realtime=args.realtime,
                         bind_host=args.bind, port_plan=plan, key=key,
                         duration_s=args.duration, out_dir=args.out,
                         progress=False if args.quiet else None,
                         neighbour_timeout_s=args.neighbour_timeout, controller=args.controller,
                         startup_timeout_s=args.startup_timeout, spin_us=args.spin_us,
                         step_timeout_s=args.step_timeout,
                         max_extrapolation_s=args.max_extrapolation, link=args.link,
                         attitude_lead=args.attitude_lead == "on", autopilot=args.autopilot,
                         telemetry_hz=args.telemetry_rate)


def _autopilot_refusal(args: argparse.Namespace, scenario) -> str | None:
    """Why ``--autopilot`` cannot fly this (None: it can); it implies ``--realtime``,
    ``--link attitude`` and the flyable controller."""
    if args.controller == "exact":
        return "flies the flyable controller's stage 1 (not --controller exact)"
    if not (math.isfinite(args.telemetry_rate) and 1.0 <= args.telemetry_rate <= 1000.0):
        return f"--telemetry-rate {args.telemetry_rate}: need a number in 1..1000 Hz"
    args.controller = "flyable"
    return None


__all__ = ["add_ground_arguments", "main_ground"]
