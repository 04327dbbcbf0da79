"""The ``quadswarm`` command line.

    quadswarm sim --scenario paper --exact --out DIR [--duration S] [--quiet]
    quadswarm sim --scenario paper --out DIR            (fixed-step run, flyable controller)
    quadswarm sweep --scenario paper --seeds 20 --out DIR
    quadswarm degrade --scenario paper --out DIR
    quadswarm plot DIR
    quadswarm bench sim [--quick]
    quadswarm airframe --instance I --scenario FILE [--gcs] [--realtime] [--quiet]
    quadswarm ground --scenario FILE [--aircraft I [J ...]] [--realtime]
    quadswarm run --scenario paper --out DIR [--realtime] [--duration S]
    quadswarm run --scenario paper --out DIR --autopilot px4|ardupilot
    quadswarm router --config docker/zenoh-router.json5 [--listen EP]
    quadswarm health --port 14580 [--host H] [--timeout S]
    quadswarm compose --scenario paper [--out docker/compose.yaml]
    quadswarm bench airframe
    quadswarm fuzz [--frames 1000000] [--target airframe|ground|both] [--signing on|off]
                   [--seed S] [--json FILE]

Environment: for the airframe, ground, run, router and health commands every option
--foo-bar takes its default from $QUADSWARM_FOO_BAR when that is set and not empty; the
command line wins (``ground.ops.environment``, the only place that reads these variables).

The composition root: the vehicle (``sitl``) and the ground (``ground``) meet only here and
in ``ground.ops`` (e.g. a scenario becomes a vehicle configuration in
``ground.ops.vehicle``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ground.ops.argtypes import duration_s, positive_int, rate_hz
from ground.ops.environment import ENV_NAMES, QuadswarmParser


class OutDirError(ValueError):
    """An output directory that cannot be created or written."""


def check_out_dir(path: Path) -> None:
    """``OutDirError`` (exit 2) before any work when ``path`` cannot take the outputs
    (:func:`ground.output.write.check_writable`)."""
    from ground.output.write import check_writable

    why = check_writable(path)
    if why:
        raise OutDirError(f"--out {why}")


def _add_sim(sub: argparse._SubParsersAction) -> None:
    from ground.scenario.model import EXACT_METHODS

    p = sub.add_parser("sim", help="run a scenario in one process (centralised)")
    p.add_argument("--scenario", required=True, help="scenario name (scenarios/NAME.toml) or path")
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("--exact", action="store_true",
                   help="exact continuous-time closed loop (reference quality, ideal rotors)")
    p.add_argument("--duration", type=duration_s, default=None, help="simulated seconds")
    p.add_argument("--rtol", type=float, default=None, help="exact mode: relative tolerance")
    p.add_argument("--atol", type=float, default=None, help="exact mode: absolute tolerance")
    p.add_argument("--method", choices=EXACT_METHODS, default=None,
                   help="exact mode: adaptive integrator")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    from ground.service.args import add_link_arguments

    add_link_arguments(p, ", in process (fixed step)")
    _add_overrides(p)


def _add_overrides(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("fixed-step overrides (default: the scenario file's values)")
    g.add_argument("--controller", choices=["exact", "flyable"], default=None)
    g.add_argument("--airframe", choices=["ideal", "realistic"], default=None,
                   help="ideal: signed unbounded rotors; realistic: rotors in [min, max]")
    g.add_argument("--motor-lag", type=float, nargs="?", const=0.02, default=None,
                   metavar="S", help="first-order motor time constant (flag alone: 0.02 s)")
    g.add_argument("--control-rate", type=rate_hz, default=None, metavar="HZ",
                   help="must divide the physics rate (refused if not)")
    g.add_argument("--rotor-max", type=float, default=None, metavar="N",
                   help="maximum thrust per rotor")


def apply_overrides(scenario, args: argparse.Namespace):
    """The scenario with the command line's fixed-step overrides, re-checked."""
    import dataclasses

    from ground.scenario.checks import check_scenario
    from ground.scenario.loader import with_overrides
    from ground.scenario.model import ScenarioError

    changes: dict = {}
    if args.controller:
        changes["controller"] = args.controller
    if args.control_rate is not None:
        changes["control_rate_hz"] = args.control_rate
    air: dict = {}
    if args.airframe:
        air["model"] = args.airframe
    if args.motor_lag is not None:
        air["motor_time_constant_s"] = args.motor_lag
    if args.rotor_max is not None:
        air["rotor_thrust_max_n"] = args.rotor_max
    if air:
        changes["airframes"] = tuple(dataclasses.replace(a, **air) for a in scenario.airframes)
    if not changes:
        return scenario
    out = with_overrides(scenario, **changes)
    try:
        check_scenario(out)
    except ScenarioError as exc:
        raise ScenarioError("<command line>", exc.key,
                            f"{exc.reason} (with the command-line overrides)") from None
    return out


def _cmd_sim(args: argparse.Namespace) -> int:
    from ground.output.write import write_outputs
    from ground.scenario.loader import load_scenario
    from ground.sim.exact import run_exact
    from ground.sim.fixed_step import run_fixed_step

    scenario = apply_overrides(load_scenario(args.scenario), args)
    check_out_dir(args.out)
    progress = False if args.quiet else None
    if args.exact:
        if args.link != "rotors":
            print("quadswarm sim: --link attitude is a fixed-step run (not with --exact)",
                  file=sys.stderr)
            return 2
        result = run_exact(scenario, duration_s=args.duration, method=args.method,
                           rtol=args.rtol, atol=args.atol, progress=progress)
    elif args.link != "rotors":
        from ground.sim.fixed_step import attitude_link_refusal

        why = attitude_link_refusal(scenario)
        if why is not None:
            print(f"quadswarm sim: {why}", file=sys.stderr)
            return 2
        result = run_fixed_step(scenario, duration_s=args.duration, progress=progress,
                                link=args.link, lead=args.attitude_lead == "on")
    else:
        result = run_fixed_step(scenario, duration_s=args.duration, progress=progress)
    paths = write_outputs(result, args.out, plots=not args.no_plots)
    s = result.summary
    print(_headline(s))
    print(f"outputs: {', '.join(str(p) for p in paths.values())}")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from ground.output.write import write_summary
    from ground.scenario.loader import load_scenario
    from ground.sim.studies import sweep

    scenario = apply_overrides(load_scenario(args.scenario), args)
    check_out_dir(args.out)
    rep = sweep(scenario, args.seeds, args.out, jobs=args.jobs, duration_s=args.duration,
                max_tilt_deg=args.max_tilt, jitter_m=args.jitter, first_seed=args.first_seed)
    write_summary(args.out / "sweep.json", rep)
    return 0 if rep["worst"]["collisions"] == 0 else 1


def _cmd_degrade(args: argparse.Namespace) -> int:
    from ground.output.write import write_summary
    from ground.scenario.loader import load_scenario
    from ground.sim.studies import degrade

    scenario = load_scenario(args.scenario)
    check_out_dir(args.out)
    rows = degrade(scenario, args.out, jobs=args.jobs,
                   duration_s=args.duration)
    write_summary(args.out / "degrade.json", {"rows": rows})
    return 0


def _headline(s: dict) -> str:
    err = max(s["final_position_error_m"])
    yaw = max(s["final_yaw_error_rad"])
    extra = ""
    if s["mode"] == "fixed-step":
        last_sat = max([t for t in s["saturation_last_s"] if t is not None], default=None)
        under = s["attitude_under_5deg_s"]
        extra = (f", controller {s['controller']} on {s['airframe']} rotors at "
                 f"{s['control_rate_hz']:g} Hz, max body rate "
                 f"{max(s['max_body_rate_rad_s']):.2f} rad/s, last rotor saturation "
                 f"{'none' if last_sat is None else f't={last_sat:.3f} s'}, guard steps "
                 f"{sum(s['guard_steps'])}, attitude error < 5 deg after "
                 f"{['-' if u is None else round(u, 3) for u in under]} s")
    return (
        f"{s['scenario']} [{s['mode']}] {s['duration_s']:.1f} s in {s['wall_time_s']:.1f} s wall "
        f"({s['real_time_factor']:.2f}x real time): collision={s['collision']}, "
        f"min separation {s['min_separation_m']:.3f} m (aircraft {s['min_separation_pair']} at "
        f"t={s['min_separation_time_s']:.2f} s), max final position error {err:.3g} m, "
        f"max final yaw error {yaw:.3g} rad, rotor thrust "
        f"[{s['rotor_thrust_min_N']:.4g}, {s['rotor_thrust_max_N']:.4g}] N, "
        f"max V2 increase {s['max_V2_increase']:.3g} of V2(0)" + extra
    )


def _cmd_plot(args: argparse.Namespace) -> int:
    from ground.output.plots import redraw

    for p in redraw(args.dir):
        print(p)
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from ground.bench.sim import bench_sim

    if args.what == "sim":
        report = bench_sim(quick=args.quick)
    elif args.what == "run":
        from ground.bench.run import bench_run

        report = bench_run(quick=args.quick)
    elif args.what == "airframe":
        from sitl.bench import bench_airframe

        report = bench_airframe(quick=args.quick)
    elif args.what == "compose":
        from ground.bench.compose import DockerUnavailable, bench_compose

        try:
            report = bench_compose(quick=args.quick)
        except DockerUnavailable as exc:
            print(f"quadswarm bench compose: {exc}", file=sys.stderr)
            return 2
    else:  # pragma: no cover - argparse restricts choices
        raise SystemExit(f"unknown benchmark {args.what}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = QuadswarmParser(prog="quadswarm", description=__doc__,
                             formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_sim(sub)
    for name, helptext in (("sweep", "random initial attitudes and positions, one run per seed"),
                           ("degrade", "lower control rates and weaker rotors: where it breaks")):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("--scenario", required=True)
        p.add_argument("--out", required=True, type=Path)
        p.add_argument("--duration", type=duration_s, default=None)
        p.add_argument("--jobs", type=positive_int, default=2, help="parallel runs")
        if name == "sweep":
            p.add_argument("--seeds", type=positive_int, default=20)
            p.add_argument("--first-seed", type=int, default=0)
            p.add_argument("--max-tilt", type=float, default=120.0, metavar="DEG")
            p.add_argument("--jitter", type=float, default=2.0, metavar="M",
                           help="uniform position jitter per axis")
            _add_overrides(p)
    from ground.bench.fuzz import add_fuzz_arguments

    add_fuzz_arguments(sub.add_parser(
        "fuzz", help="fuzzed MAVLink frames at a live airframe and ground agent"))
    p = sub.add_parser("plot", help="redraw the figures of an output directory from its log")
    p.add_argument("dir", type=Path)
    p = sub.add_parser("bench", help="benchmarks (print sim-seconds per wall-second)")
    p.add_argument("what", choices=["sim", "airframe", "run", "compose"])
    p.add_argument("--quick", action="store_true", help="short horizons (smoke test)")
    p.add_argument("--json", type=Path, default=None, help="also write the report as JSON")
    from ground.ops.vehicle import add_airframe_arguments

    p = sub.add_parser("airframe", help="one simulated quadrotor as a MAVLink 2 vehicle on UDP")
    add_airframe_arguments(p)
    from ground.service.args import add_ground_arguments

    p = sub.add_parser("ground", help="the ground coordination service (agents over Zenoh)")
    add_ground_arguments(p)
    p = sub.add_parser("run", help="the swarm end to end: airframe processes + ground service")
    p.add_argument("--scenario", required=True)
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--realtime", action="store_true", help="wall-clock pacing (no lockstep)")
    p.add_argument("--duration", type=duration_s, default=None, help="simulated seconds")
    p.add_argument("--swarm", default="default")
    p.add_argument("--base-port", type=int, default=None,
                   help="one UDP port scheme for all instances (protocol.ports)")
    p.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="stop everything after S wall seconds")
    p.add_argument("--spin-us", type=float, default=None, metavar="US",
                   help="lockstep: every process busy-polls (yielding the CPU) this long for "
                        "its next datagram before blocking (default 2000; 0: always block, "
                        "for a machine you share)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--signing", choices=["on", "off"], default=None,
                   help="MAVLink 2 signing with a key generated for the run (default on; "
                        "off with --autopilot)")
    p.add_argument("--signing-key-file", default=None, metavar="F",
                   help="sign with this key instead of a generated one")
    p.add_argument("--zenoh-auth", choices=["on", "off"], default="on",
                   help="Zenoh user/password and access rules generated for the run")
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="the ground's Zenoh JSON5 config (replaces the generated auth)")
    p.add_argument("--zenoh-listen", default=None, metavar="ENDPOINT",
                   help="the ground's Zenoh endpoint (default tcp/127.0.0.1:<free port>)")
    from ground.service.args import add_link_arguments

    add_link_arguments(p, ", lockstep only")
    p.set_defaults(link=None)  # None: not given (rotors; --autopilot implies attitude)
    p.add_argument("--autopilot", choices=["px4", "ardupilot"], default=None,
                   help="a stock PX4 / ArduPilot SITL per aircraft between airframe and "
                        "agent ($QUADSWARM_PX4_BIN / $QUADSWARM_ARDUPILOT_BIN; real time, "
                        "attitude link, unsigned MAVLink: docs/autopilot-in-the-loop.md)")
    from ground.ops.launcher import per_process_arg

    p.add_argument("--airframes-per-process", type=per_process_arg, default=None, metavar="K|auto",
                   help="vehicles per airframe process (default 1: one process per aircraft; "
                        "auto: ceil(N / (cores - 1)), one core left to the ground; "
                        "docs/performance.md)")
    from ground.ops.router import add_router_arguments

    p = sub.add_parser("router", help="a Zenoh router (zenoh-python) from a JSON5 config")
    add_router_arguments(p)
    from sitl.health import add_health_arguments

    p = sub.add_parser("health", help="exit 0 if the airframe on a port answers a heartbeat")
    add_health_arguments(p)
    from ground.ops.compose import add_compose_arguments

    p = sub.add_parser("compose", help="write the docker-compose file of a scenario's swarm")
    add_compose_arguments(p)
    for name in ENV_COMMANDS:
        sub.choices[name].env_defaults = True
        sub.choices[name].env_names = ENV_NAMES.get(name, {})
    return parser


#: subcommands whose options default from QUADSWARM_* variables (the deployed processes)
ENV_COMMANDS = ("airframe", "ground", "run", "router", "health")


def _cmd_fuzz(args: argparse.Namespace) -> int:
    from ground.bench.fuzz import main_fuzz

    return main_fuzz(args)


def _cmd_airframe(args: argparse.Namespace) -> int:
    from ground.ops.vehicle import main_airframe

    return main_airframe(args)


def _cmd_ground(args: argparse.Namespace) -> int:
    from ground.service.args import main_ground

    return main_ground(args)


def _cmd_run(args: argparse.Namespace) -> int:
    from ground.ops.launcher import main_run

    return main_run(args)


def _cmd_router(args: argparse.Namespace) -> int:
    from ground.ops.router import main_router

    return main_router(args)


def _cmd_health(args: argparse.Namespace) -> int:
    from sitl.health import main_health

    return main_health(args)


def _cmd_compose(args: argparse.Namespace) -> int:
    from ground.ops.compose import main_compose

    return main_compose(args)


def _health_parser() -> QuadswarmParser:
    """``quadswarm health`` alone: the healthcheck runs every few seconds in every airframe
    container, so it skips the imports (numba, zenoh) of the full parser."""
    from sitl.health import add_health_arguments

    p = QuadswarmParser(prog="quadswarm health",
                        description="exit 0 if the airframe on a port answers a heartbeat")
    add_health_arguments(p)
    p.env_defaults = True
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["health"]:
        from sitl.health import main_health

        return main_health(_health_parser().parse_args(argv[1:]))
    args = build_parser().parse_args(argv)
    from ground.scenario.model import ScenarioError

    try:
        handler = {"sim": _cmd_sim, "plot": _cmd_plot, "bench": _cmd_bench,
                   "sweep": _cmd_sweep, "degrade": _cmd_degrade, "fuzz": _cmd_fuzz,
                   "airframe": _cmd_airframe, "ground": _cmd_ground,
                   "run": _cmd_run, "router": _cmd_router, "health": _cmd_health,
                   "compose": _cmd_compose}[args.command]
        return handler(args)
    except ScenarioError as exc:
        print(f"quadswarm: scenario error: {exc}", file=sys.stderr)
        return 2
    except OutDirError as exc:
        print(f"quadswarm: {exc}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"quadswarm: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("quadswarm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
