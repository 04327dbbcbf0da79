"""``quadswarm run``: the swarm end to end as separate OS processes.

Starts one airframe process per aircraft (``quadswarm airframe --instance I``) or, with
``airframes_per_process`` K > 1 (``--airframes-per-process K|auto``, :func:`airframes_per_process`),
one per group of K consecutive instances (``quadswarm airframe --instances A-B``,
``sitl.vehicle.host``), and the ground
service (``quadswarm ground``) — the very commands users run, as ``python -m ground.cli`` —
waits for the ground service to finish the scenario, and
shuts everything down. Any of: Ctrl-C / SIGTERM, a child that exits early, or the timeout
stops every process and says why; children die with the launcher (PR_SET_PDEATHSIG), so no
orphan survives even a ``kill -9`` of the launcher. Outputs are the ground service's
(``log.csv``, ``figures/``, and ``summary.json`` written last, only for a completed run);
the launcher adds the airframes' exit codes and its own reason to ``run.json``.

Authenticated by default (docs/security.md): the launcher generates a MAVLink signing key
and the Zenoh identities of the run (:func:`ground.ops.secrets.write_run_secrets`) in a
private temporary directory (never the output directory), gives every child
``--signing-key-file`` and the ground its Zenoh config (user/password, access rules), and
removes the directory when the run ends, however it ends (but a ``kill -9`` of the
launcher: the directory, mode 0700, then stays in the temporary directory).
``signing="off"`` / ``zenoh_auth=False`` opt out; an operator's key file or Zenoh config
replaces the generated one.

``autopilot="px4"|"ardupilot"`` (``quadswarm run --autopilot``, docs/autopilot-in-the-loop.md)
puts a stock autopilot between each airframe and its agent: the airframes run the simulator
backend of that autopilot and start landed (``--backend X --start landed``), one autopilot
process per aircraft (``ground.ops.autopilots``: argv, environment, a working directory
under ``OUT/autopilots/``, its output in ``OUT/logs/``), then ``quadswarm ground
--autopilot X`` (real time, attitude link; MAVLink unsigned, as stock autopilots start).
:func:`autopilot_refusal` and :func:`ground.ops.autopilots.missing` are checked before any
process starts.
"""

from __future__ import annotations

import argparse
import atexit
import ctypes
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from ground.ops import autopilots as ap
from ground.ops.secrets import RunSecrets, write_run_secrets
from protocol import ports

PR_SET_PDEATHSIG = 1
#: the ``quadswarm`` command of this interpreter
QUADSWARM = (sys.executable, "-m", "ground.cli")
#: lockstep: how long every process busy-polls (yielding the CPU) for its next datagram
#: before it blocks. A blocking wait costs a wake-up per datagram (tens of microseconds on a
#: VM, for the sender and the sleeper), which is most of a lockstep step; spinning trades
#: that for CPUs kept busy while the swarm runs. ``--spin-us 0`` always blocks.
DEFAULT_SPIN_US = 2000.0


#: the QUADSWARM_* variables the children see; the launcher passes every other setting as a
#: flag, so an operator's variables for a deployment (compose) cannot change the run
CHILD_ENV_PREFIXES = ("QUADSWARM_SIGNING_KEY", "QUADSWARM_ZENOH_")


def child_environment(environ: dict[str, str] | None = None) -> dict[str, str]:
    """The children's environment: ours without QUADSWARM_* variables but the signing key's
    and the Zenoh session's (:data:`CHILD_ENV_PREFIXES`)."""
    env = os.environ if environ is None else environ
    return {k: v for k, v in env.items()
            if not k.startswith("QUADSWARM_") or k.startswith(CHILD_ENV_PREFIXES)}


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: ``--airframes-per-process auto``: aircraft per airframe process = ceil(N / (cores - 1)):
#: one core is the ground's, the airframe processes share the others (each hosts its share
#: of the swarm in one interpreter: ``sitl.vehicle.host``); one host of all N on 2 cores, 1
#: when N < cores. In lockstep the ground's step is the bottleneck: two hosts on the 2-core
#: machine ran the paper at 1.1-1.4x where one ran it at 2.8-4.4x (docs/performance.md)
AUTO = "auto"


def airframes_per_process(value: int | str, n_aircraft: int,
                          cpu_count: int | None = None) -> int:
    """The number of vehicles per airframe process: ``value`` (>= 1, at most N) or, for
    ``"auto"``, ceil(N / (cpu_count - 1)) (cpu_count: ``os.cpu_count()``; :data:`AUTO`).
    ValueError naming the flag for anything else."""
    if value == AUTO:
        cores = cpu_count if cpu_count is not None else (os.cpu_count() or 1)
        return max(1, math.ceil(n_aircraft / max(1, cores - 1)))
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"--airframes-per-process {value!r}: need a whole number >= 1 or "
                         f"'{AUTO}'")
    if value > n_aircraft:
        raise ValueError(f"--airframes-per-process {value}: more than the scenario's "
                         f"{n_aircraft} aircraft")
    return value


def per_process_arg(text: str) -> int | str:
    """argparse type of ``--airframes-per-process``: a whole number >= 1 or ``auto`` (more
    than the scenario's aircraft is refused once the scenario is loaded)."""
    if text.strip().lower() == AUTO:
        return AUTO
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1 or '{AUTO}', got "
                                         f"{text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1 or '{AUTO}', got {v}")
    return v


def airframe_groups(n_aircraft: int, per_process: int) -> list[list[int]]:
    """Instances 0..N-1 in consecutive groups of ``per_process`` (the last may be smaller)."""
    return [list(range(a, min(a + per_process, n_aircraft)))
            for a in range(0, n_aircraft, per_process)]


def group_name(group: list[int]) -> str:
    """The child (and compose service) name of an airframe process: ``airframe-I`` for one
    vehicle (as before), ``airframes-A-B`` for a host of instances A..B."""
    if len(group) == 1:
        return f"airframe-{group[0]}"
    return f"airframes-{group[0]}-{group[-1]}"


class Launcher:
    def __init__(self, scenario_arg: str, n_aircraft: int, out_dir: Path, *,
                 realtime: bool = False, duration: float | None = None,
                 quiet: bool = False, swarm: str = "default", base_port: int | None = None,
                 zenoh_listen: str | None = None, timeout_s: float | None = None,
                 extra_ground: list[str] | None = None,
                 extra_airframe: list[str] | None = None,
                 spin_us: float = DEFAULT_SPIN_US, signing: bool = True,
                 signing_key_file: str | None = None, zenoh_auth: bool = True,
                 zenoh_config: str | None = None, link: str = "rotors",
                 attitude_lead: bool = True, autopilot: str | None = None,
                 airframes_per_process: int = 1) -> None:
        if autopilot is not None and autopilot not in ap.AUTOPILOTS:
            raise ValueError(f"autopilot must be one of {', '.join(ap.AUTOPILOTS)}, "
                             f"got {autopilot!r}")
        self.autopilot = autopilot
        if not isinstance(airframes_per_process, int) or airframes_per_process < 1:
            raise ValueError("airframes_per_process must be a whole number >= 1, got "
                             f"{airframes_per_process!r}")
        if autopilot is not None and airframes_per_process != 1:
            raise ValueError(f"--airframes-per-process: the --autopilot {autopilot} airframes "
                             "run the simulator backend, one process per aircraft")
        #: vehicles per airframe process (``sitl.vehicle.host`` when > 1)
        self.per_process = min(airframes_per_process, max(1, n_aircraft))
        if autopilot is not None:  # the ground's --autopilot mode is real time, attitude link
            link, realtime, signing = "rotors", True, False
        if link not in ("rotors", "attitude"):
            raise ValueError(f"link must be rotors or attitude, got {link!r}")
        if link == "attitude" and realtime:
            raise ValueError("--link attitude is lockstep only (not with --realtime)")
        self.link = link
        self.attitude_lead = attitude_lead
        self.scenario_arg = scenario_arg
        self.n = n_aircraft
        self.out_dir = Path(out_dir)
        self.realtime = realtime
        self.duration = duration
        self.quiet = quiet
        self.swarm = swarm
        self.base_port = base_port
        self.zenoh_listen = zenoh_listen or f"tcp/127.0.0.1:{free_tcp_port()}"
        self.timeout_s = timeout_s
        self.extra_ground = extra_ground or []
        self.extra_airframe = extra_airframe or []
        if not (math.isfinite(spin_us) and spin_us >= 0.0):
            raise ValueError(f"spin_us must be a finite number >= 0, got {spin_us}")
        self.spin_us = 0.0 if realtime else float(spin_us)
        self.signing = signing
        self.signing_key_file = signing_key_file
        self.zenoh_auth = zenoh_auth and zenoh_config is None
        self.zenoh_config = zenoh_config
        self.secrets: RunSecrets | None = None
        self.children: dict[str, subprocess.Popen] = {}
        self.reason: str | None = None
        self.scenario = None  # loaded by start()

    def _spawn(self, name: str, args: list[str], log_path: Path | None) -> None:
        out = open(log_path, "w") if log_path else subprocess.DEVNULL  # noqa: SIM115
        self.children[name] = subprocess.Popen(
            [*QUADSWARM, *args], stdout=out, stderr=subprocess.STDOUT if log_path
            else None, stdin=subprocess.DEVNULL, env=self._env(),
            preexec_fn=_die_with_parent)

    def _env(self) -> dict[str, str]:
        """:func:`child_environment`, without any signing key when signing is off."""
        env = child_environment()
        if not self.signing:
            env = {k: v for k, v in env.items() if not k.startswith("QUADSWARM_SIGNING_KEY")}
        return env

    def start(self) -> None:
        from ground.ops.warm import warm_caches
        from ground.scenario.loader import load_scenario

        # once here, not in every child at once (ground.ops.warm)
        self.scenario = load_scenario(self.scenario_arg)
        warm_caches(self.scenario, None if self.quiet else "quadswarm run")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        logs = self.out_dir / "logs"
        logs.mkdir(exist_ok=True)
        if self.autopilot is not None:
            self._start_with_autopilots()
            return
        bp = ["--base-port", str(self.base_port)] if self.base_port else []
        # a caller that passes its own key in the extra arguments signs (fuzz benches)
        caller_signs = "--signing-key-file" in self.extra_ground + self.extra_airframe
        self.secrets = write_run_secrets(
            signing=self.signing and self.signing_key_file is None and not caller_signs,
            zenoh_auth=self.zenoh_auth,
            ground_aircraft=tuple(ports.system_id(i) for i in range(self.n)))
        atexit.register(self.secrets.remove)  # also when a caller never calls stop()
        key = self.signing_key_file or self.secrets.signing_key_file
        auth = ["--signing-key-file", str(key)] if self.signing and key else []
        zconf = self.zenoh_config or self.secrets.ground_zenoh_config
        zen = ["--zenoh-config", str(zconf)] if zconf else []
        if self.per_process > 1:  # the hosts' batched physics kernel, compiled once here
            from sitl.vehicle.physics import compile_rows

            compile_rows()
        for group in airframe_groups(self.n, self.per_process):
            which = (["--instance", str(group[0])] if self.per_process == 1 else
                     ["--instances", f"{group[0]}-{group[-1]}"])
            args = ["airframe", *which, "--scenario", self.scenario_arg,
                    "--quiet", *bp, *auth, *self.extra_airframe]
            if self.realtime:
                args.append("--realtime")
            elif self.spin_us:
                args += ["--spin-us", repr(self.spin_us)]
            name = group_name(group)
            self._spawn(name, args, logs / f"{name}.log")
        g = ["ground", "--scenario", self.scenario_arg, "--out", str(self.out_dir),
             "--swarm", self.swarm, "--zenoh-listen", self.zenoh_listen, "--bind", "127.0.0.1",
             *bp, *auth, *zen, *self.extra_ground]
        if self.realtime:
            g.append("--realtime")
        elif self.spin_us:
            g += ["--spin-us", repr(self.spin_us)]
        if self.duration is not None:
            g += ["--duration", str(self.duration)]
        if self.link != "rotors":
            g += ["--link", self.link, "--attitude-lead", "on" if self.attitude_lead else "off"]
        if self.quiet:
            g.append("--quiet")
        # The ground service's progress bar and log go to our stderr.
        self.children["ground"] = subprocess.Popen(
            [*QUADSWARM, *g], stdin=subprocess.DEVNULL,
            stdout=open(logs / "ground.out", "w"),  # noqa: SIM115
            env=self._env(), preexec_fn=_die_with_parent)

    def _start_with_autopilots(self) -> None:
        """Airframes on the autopilot's simulator link, landed; the autopilots; the ground
        in its ``--autopilot`` mode (module docstring)."""
        assert self.autopilot is not None and self.scenario is not None
        logs = self.out_dir / "logs"
        bp = ["--base-port", str(self.base_port)] if self.base_port else []
        self.secrets = write_run_secrets(
            signing=False, zenoh_auth=self.zenoh_auth,
            ground_aircraft=tuple(ports.system_id(i) for i in range(self.n)))
        atexit.register(self.secrets.remove)
        zconf = self.zenoh_config or self.secrets.ground_zenoh_config
        zen = ["--zenoh-config", str(zconf)] if zconf else []
        for i in range(self.n):
            self._spawn(f"airframe-{i}", [
                "airframe", "--instance", str(i), "--scenario", self.scenario_arg, "--quiet",
                "--backend", self.autopilot, "--start", "landed", "--bind-host", "127.0.0.1",
                *self.extra_airframe], logs / f"airframe-{i}.log")
        for i in range(self.n):
            cmd = self.autopilot_command(i)
            self.children[cmd.name] = subprocess.Popen(
                list(cmd.argv), cwd=cmd.cwd, env=cmd.environment(self._env()),
                stdin=subprocess.DEVNULL, stdout=open(logs / f"{cmd.name}.log", "w"),  # noqa: SIM115
                stderr=subprocess.STDOUT, preexec_fn=_die_with_parent)
        g = ["ground", "--autopilot", self.autopilot, "--scenario", self.scenario_arg,
             "--out", str(self.out_dir), "--swarm", self.swarm,
             "--zenoh-listen", self.zenoh_listen, "--bind", "127.0.0.1", *bp, *zen,
             *self.extra_ground]
        if self.duration is not None:
            g += ["--duration", str(self.duration)]
        if self.quiet:
            g.append("--quiet")
        self.children["ground"] = subprocess.Popen(
            [*QUADSWARM, *g], stdin=subprocess.DEVNULL,
            stdout=open(logs / "ground.out", "w"),  # noqa: SIM115
            env=self._env(), preexec_fn=_die_with_parent)

    def autopilot_command(self, i: int) -> ap.AutopilotCommand:
        """The autopilot process of instance ``i`` (``ground.ops.autopilots``), its working
        directory ``OUT/autopilots/<name>`` made ready."""
        assert self.autopilot is not None
        work = self.out_dir / "autopilots" / f"{self.autopilot}-{i}"
        if self.autopilot == "px4":
            exe = os.environ[ap.PX4_BIN_ENV]
            etc = ap.prepare_px4_workdir(exe, work)
            return ap.px4_command(exe, i, str(work), str(etc))
        from ground.ops.vehicle import airframe_config_from_scenario
        from sitl.model.quaternion import euler_from_quat

        work.mkdir(parents=True, exist_ok=True)
        cfg = airframe_config_from_scenario(self.scenario, i)  # its home: the airframe's
        yaw = float(euler_from_quat(cfg.initial_state[6:10].copy())[2])
        return ap.ardupilot_command(
            os.environ[ap.ARDUPILOT_BIN_ENV], i, str(work),
            ground_port=ports.PortPlan(base_port=self.base_port).offboard_remote(i),
            home=cfg.home, yaw_rad=yaw)

    def wait(self) -> int:
        deadline = None if self.timeout_s is None else time.monotonic() + self.timeout_s
        ground = self.children["ground"]
        try:
            while True:
                rc = ground.poll()
                if rc is not None:
                    if rc != 0:
                        self.reason = f"ground service exited with code {rc}"
                    break
                for name, p in self.children.items():
                    if name != "ground" and p.poll() is not None:
                        self.reason = f"{name} exited early with code {p.returncode}"
                        break
                if self.reason:
                    break
                if deadline and time.monotonic() > deadline:
                    self.reason = f"timeout after {self.timeout_s:.0f} s"
                    break
                time.sleep(0.1)
        except KeyboardInterrupt:
            self.reason = "interrupted (Ctrl-C)"
        except _Terminated:
            self.reason = "terminated (SIGTERM)"
        finally:
            self.stop()
        return 0 if self.reason is None else 1

    def stop(self) -> None:
        for p in self.children.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        t_end = time.monotonic() + 5.0
        for p in self.children.values():
            try:
                p.wait(timeout=max(0.1, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        if self.secrets is not None:  # every child is gone: nobody reads them any more
            self.secrets.remove()

    def report(self) -> dict:
        rep = {"reason": self.reason, "completed": self.reason is None,
               "exit_codes": {n: p.returncode for n, p in self.children.items()},
               "zenoh_endpoint": self.zenoh_listen, "spin_us": self.spin_us,
               "signing": bool(self.signing), "autopilot": self.autopilot,
               "airframes_per_process": self.per_process,
               "airframe_processes": len(airframe_groups(self.n, self.per_process)),
               "zenoh_auth": "generated" if self.zenoh_auth else
               ("operator config" if self.zenoh_config else "off")}
        tmp = self.out_dir / "run.json.partial"
        tmp.write_text(json.dumps(rep, indent=2) + "\n")
        os.replace(tmp, self.out_dir / "run.json")
        if self.reason is not None:
            summ = self.out_dir / "summary.json"
            if summ.exists():  # never pass an interrupted run off as complete
                os.replace(summ, self.out_dir / "summary.incomplete.json")
        return rep


class _Terminated(Exception):
    """SIGTERM to the launcher: stop the children and clean up like Ctrl-C."""


def _on_sigterm(signum, frame) -> None:
    raise _Terminated


def _fmt(value, spec: str) -> str:
    """A summary number for the headline; stored non-finite values ("inf": one aircraft,
    no pair) and missing ones print as they are."""
    try:
        return format(float(value), spec)
    except (TypeError, ValueError):
        return str(value)


def autopilot_refusal(args) -> str | None:
    """Why ``quadswarm run --autopilot X`` refuses the other options given (None: accepted).
    The ground's autopilot mode is real time on the attitude link, unsigned (stock autopilots
    start without a signing key) and PX4's ports are fixed (px4-rc.mavlink)."""
    x = args.autopilot
    if getattr(args, "link", None) == "rotors":
        return (f"--autopilot {x} flies attitude setpoints (SET_ATTITUDE_TARGET) through the "
                f"autopilot: not with --link rotors")
    if getattr(args, "signing", None) == "on":
        return (f"--autopilot {x}: MAVLink to a stock autopilot is unsigned (it starts without "
                "a key): not with --signing on")
    if getattr(args, "signing_key_file", None):
        return (f"--autopilot {x}: MAVLink to a stock autopilot is unsigned: not with "
                "--signing-key-file")
    if x == "px4" and args.base_port is not None:
        return ("--autopilot px4: PX4 sends instance I's MAVLink to UDP 14540+I "
                "(px4-rc.mavlink): not with --base-port")
    return None


def _autopilot_checks(args, n_aircraft: int | None) -> int | None:
    """Exit code 2 (with the reasons on stderr) when ``--autopilot`` cannot run."""
    why = autopilot_refusal(args)
    if why is None and n_aircraft is not None and args.autopilot == "px4" \
            and n_aircraft > ap.PX4_MAX_INSTANCE + 1:
        why = (f"--autopilot px4: {n_aircraft} aircraft, but PX4 sends every instance above "
               f"{ap.PX4_MAX_INSTANCE} to UDP 14549 (px4-rc.mavlink): at most "
               f"{ap.PX4_MAX_INSTANCE + 1}")
    if why is not None:
        print(f"quadswarm run: {why}", file=sys.stderr)
        return 2
    return None


def main_run(args) -> int:
    from ground.scenario.loader import load_scenario

    autopilot = getattr(args, "autopilot", None)
    if autopilot is not None:  # before anything starts: options, then the binaries
        rc = _autopilot_checks(args, None)
        if rc is not None:
            return rc
        items = ap.missing(autopilot)
        if items:
            print(f"quadswarm run: --autopilot {autopilot}: cannot start, missing:",
                  file=sys.stderr)
            for item in items:
                print(f"  {item}", file=sys.stderr)
            return 2
    scenario = load_scenario(args.scenario)
    if autopilot is not None:
        rc = _autopilot_checks(args, scenario.n_aircraft)
        if rc is not None:
            return rc
    link = getattr(args, "link", None) or "rotors"
    if autopilot is None and link == "attitude" and not args.realtime:
        from ground.sim.fixed_step import attitude_link_refusal

        why = attitude_link_refusal(scenario)
        if why is not None:  # refused before anything starts
            print(f"quadswarm run: {why}", file=sys.stderr)
            return 2
    from ground.output.write import check_writable

    why = check_writable(Path(args.out))
    if why:
        print(f"quadswarm run: --out {why}", file=sys.stderr)
        return 2
    signing = (getattr(args, "signing", None) or "on") != "off"
    try:
        per = getattr(args, "airframes_per_process", None)
        per = 1 if per is None else airframes_per_process(per, scenario.n_aircraft)
    except ValueError as exc:
        print(f"quadswarm run: {exc}", file=sys.stderr)
        return 2
    try:
        launcher = Launcher(args.scenario, scenario.n_aircraft, args.out,
                            realtime=args.realtime, duration=args.duration, quiet=args.quiet,
                            swarm=args.swarm, base_port=args.base_port, timeout_s=args.timeout,
                            spin_us=DEFAULT_SPIN_US if args.spin_us is None else args.spin_us,
                            zenoh_listen=getattr(args, "zenoh_listen", None), signing=signing,
                            signing_key_file=getattr(args, "signing_key_file", None),
                            zenoh_auth=getattr(args, "zenoh_auth", "on") != "off",
                            zenoh_config=getattr(args, "zenoh_config", None),
                            link=link,
                            attitude_lead=getattr(args, "attitude_lead", "on") == "on",
                            autopilot=autopilot, airframes_per_process=per)
    except ValueError as exc:
        print(f"quadswarm run: {exc}", file=sys.stderr)
        return 2
    old = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        try:
            launcher.start()
        except (_Terminated, KeyboardInterrupt):
            launcher.reason = "stopped while starting"
            launcher.stop()
            rc = 1
        except BaseException:
            launcher.stop()
            raise
        else:
            rc = launcher.wait()
    finally:
        signal.signal(signal.SIGTERM, old)
    rep = launcher.report()
    if rc:
        print(f"quadswarm run: stopped: {rep['reason']}", file=sys.stderr)
        return rc
    summary = json.loads((Path(args.out) / "summary.json").read_text())
    errs = summary.get("final_position_error_m") or [float("nan")]
    print(f"quadswarm run: {scenario.name} [{summary.get('mode')}] completed in "
          f"{_fmt(summary.get('wall_time_s', 0), '.1f')} s wall: "
          f"collision={summary.get('collision')}, min separation "
          f"{_fmt(summary.get('min_separation_m', float('nan')), '.3f')} m, max final "
          f"position error {_fmt(max(errs), '.3g')} m; outputs in {args.out}")
    return 0
