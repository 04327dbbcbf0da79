"""``quadswarm compose``: the docker-compose deployment of a scenario's swarm, for any N.

    quadswarm compose --scenario paper [--out docker/compose.yaml] [--swarm NAME]
                      [--image NAME] [--base-port B] [--realtime] [--signing-key-file F]
                      [--auth on|off] [--router-override docker/compose.router.yaml]

One service per process of the distributed swarm (the same processes ``quadswarm run``
starts on one host):

``zenoh-router``
    the official ``eclipse/zenoh`` image (tag = the installed zenoh-python's version, so the
    wire protocol matches), ``zenohd --config`` on ``docker/zenoh-router.json5`` mounted
    read-only; publishes 7447/tcp so agents on other hosts can connect.
``airframe-I`` (I = 0..N-1)
    ``quadswarm airframe --instance I`` in lockstep (``QUADSWARM_REALTIME=1`` for wall-clock
    pacing), bound to 0.0.0.0 and sending telemetry to the ``ground`` service on 14540+I;
    healthy when it answers a MAVLink heartbeat (``quadswarm health``); restarted on failure.
``ground``
    ``quadswarm ground`` with every agent, a Zenoh client of the router, its MAVLink sockets
    on 14540..14540+N-1/udp (published, so airframes or real vehicles on other hosts can
    reach it), outputs in the named volume ``quadswarm-out`` at ``/out``; it starts when the
    router is up and every airframe is healthy.

Authenticated by default (docs/security.md): the deployment's secrets are generated next to
the compose file, in ``secrets/`` (``docker/secrets/`` for the shipped file; mode 0600,
gitignored; kept when the file is regenerated, delete them to rotate;
:func:`ground.ops.secrets.write_deployment_secrets`) and handed to the services as compose
``secrets:`` (mounted at ``/run/secrets/NAME``): the MAVLink signing key to every quadswarm
service, the router's Zenoh config (user/password dictionary, access rules) to the router,
the ground's Zenoh credentials to the ground. ``--auth off`` generates the unauthenticated
deployment (router on ``docker/zenoh-router.json5``, signing only with
``QUADSWARM_SIGNING_KEY`` / ``--signing-key-file``).

Operator settings read at ``docker compose up`` time are ``QUADSWARM_*`` environment
variables, interpolated as ``${QUADSWARM_SWARM:-default}`` (the CLI reads the very same
names, :class:`ground.ops.environment.QuadswarmParser`); the topology (N, instance numbers, ports,
hostnames, mounts) is fixed when the file is generated.

``--router-override PATH`` also writes the override file that runs the router service as
``quadswarm router`` in the swarm's image where the router image cannot be pulled
(``docker/compose.router.yaml`` for the shipped file; :func:`router_override_yaml`).

:func:`compose_services` is the model (also used to reproduce the topology without Docker,
e.g. in network namespaces: ``Service.local_command`` is each service's ``quadswarm`` argv);
:func:`compose_yaml` renders it deterministically.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

from ground.ops.launcher import airframe_groups, group_name, per_process_arg
from ground.ops.launcher import airframes_per_process as resolve_per_process
from ground.ops.secrets import DEPLOYMENT_SECRETS, SIGNING_KEY_NAME, ZENOH_USERS_NAME
from protocol import ports

REPO_ROOT = Path(__file__).resolve().parents[2]
DOCKER_DIR = REPO_ROOT / "docker"
ROUTER_CONFIG_FILE = DOCKER_DIR / "zenoh-router.json5"

ROUTER = "zenoh-router"
GROUND = "ground"
ZENOH_PORT = 7447
DEFAULT_IMAGE = "quadswarm:latest"
OUT_VOLUME = "quadswarm-out"
#: where things live inside the containers
SCENARIO_MOUNT = "/scenarios"
ROUTER_CONFIG_MOUNT = "/etc/zenoh/router.json5"
SIGNING_KEY_MOUNT = "/run/secrets/quadswarm-signing-key"
OUT_MOUNT = "/out"
#: where compose mounts secrets in a container
SECRETS_MOUNT = "/run/secrets"
#: the secrets' directory relative to the compose file (``docker/secrets`` when shipped)
SECRETS_DIR = "./secrets"
#: the uid/gid of the quadswarm image's user (docker/Dockerfile): compose bind-mounts secret
#: files with their host owner and mode, so a root-generated 0600 file is given to it
IMAGE_UID = 1000
ROUTER_CONFIG_SECRET = "quadswarm-zenoh-router.json5"
GROUND_ZENOH_SECRET = "quadswarm-zenoh-ground.json5"

#: healthcheck timing: the first start may compile the numba kernels (~30 s on 2 cores); a
#: probe costs ~0.2 s of CPU (interpreter start), so six probes every 10 s take ~7 % of two
#: cores (compose v1 has no faster start-up interval)
HEALTH_INTERVAL = "10s"
HEALTH_TIMEOUT = "5s"
HEALTH_RETRIES = 3
HEALTH_START_PERIOD = "120s"
HEALTH_PROBE_TIMEOUT_S = 3.0


def zenoh_version() -> str:
    """Version of the installed zenoh-python (the router image's tag must match it)."""
    return importlib.metadata.version("eclipse-zenoh")


@dataclass(frozen=True)
class Service:
    """One compose service.

    ``command`` is what compose passes to the image's entrypoint (``entrypoint``:
    ``quadswarm`` for our image, ``zenohd`` for the router image); ``local_command`` is the
    ``quadswarm`` argv that runs the same service without Docker (for the router:
    ``quadswarm router``, zenoh-python in router mode from the same config).
    ``environment`` holds the defaults of the operator's ``QUADSWARM_*`` variables (the
    YAML renders them as ``${NAME:-default}``). ``healthcheck`` is a ``quadswarm`` argv;
    ``depends_on`` pairs (service, condition); ``ports`` / ``volumes`` in compose's short
    syntax (``HOST:CONTAINER[/udp]``, ``SOURCE:TARGET[:ro]``).
    """

    name: str
    command: tuple[str, ...]
    environment: dict[str, str] = field(default_factory=dict)
    image: str = DEFAULT_IMAGE
    entrypoint: str = "quadswarm"
    local_command: tuple[str, ...] = ()
    hostname: str = ""
    build: bool = True
    ports: tuple[str, ...] = ()
    volumes: tuple[str, ...] = ()
    healthcheck: tuple[str, ...] = ()
    depends_on: tuple[tuple[str, str], ...] = ()
    restart: str = "no"
    secrets: tuple[str, ...] = ()  # compose secrets (names; mounted at /run/secrets/NAME)
    #: rendered only when set (``--autopilot``), so the other files stay byte for byte
    network_mode: str = ""  # e.g. "service:ground": that service's network namespace
    set_entrypoint: bool = False  # render ``entrypoint: [entrypoint]`` (the image's is replaced)
    literal_environment: dict[str, str] = field(default_factory=dict)  # no ${NAME:-} defaults
    #: an airframe service's instances (not rendered; several: a host, ``--instances``)
    instances: tuple[int, ...] = ()


def _scenario_arg(scenario_file: str | Path, scenario_path: str) -> tuple[str, int]:
    """The scenario argument the services get and the number of aircraft."""
    from ground.scenario.loader import load_scenario

    s = load_scenario(scenario_file)
    if s.source is None:  # generated (sphere-N): every process regenerates it from the name
        return s.name, s.n_aircraft
    return f"{scenario_path.rstrip('/')}/{Path(s.source).name}", s.n_aircraft


def compose_services(scenario_file: str | Path, *, swarm: str = "default",
                     image: str = DEFAULT_IMAGE, zenoh_image: str | None = None,
                     scenario_path: str = SCENARIO_MOUNT,
                     scenario_dir_host: str = "../scenarios",
                     router_config: str = ROUTER_CONFIG_MOUNT,
                     router_config_host: str = "./zenoh-router.json5",
                     base_port: int | None = None, realtime: bool = False,
                     signing_key_file: str | None = None,
                     zenoh_port: int = ZENOH_PORT, out_path: str = OUT_MOUNT,
                     auth: bool = True, secrets_path: str = SECRETS_MOUNT,
                     autopilot: str | None = None, autopilot_image: str | None = None,
                     autopilot_bin: str | None = None,
                     autopilot_file_host: str | None = None,
                     airframes_per_process: int = 1) -> list[Service]:
    """The services of the swarm of ``scenario_file`` (a name or TOML path; N = its aircraft).

    ``scenario_path`` is the directory the services see the scenario file in (the compose
    mount point; a host path to run the commands without containers); ``scenario_dir_host``
    and ``router_config_host`` are the mount sources relative to the compose file;
    ``router_config`` the router config's path as the router sees it. ``signing_key_file``
    (host path) is mounted read-only and given to every quadswarm service. ``out_path`` is
    the ground service's output directory (the output volume's mount point).
    ``auth``: the deployment's generated secrets (module docstring) as the services see
    them under ``secrets_path`` (a host directory to run the commands without containers);
    then ``router_config`` is unused (the router's config is a secret) and an operator's
    ``signing_key_file`` still replaces the generated key.
    ``autopilot`` ("px4" / "ardupilot"): the stock autopilot in the loop
    (:func:`autopilot_services`; the other ``autopilot_*`` arguments are its).
    ``airframes_per_process`` K > 1: one airframe service per group of K consecutive
    instances, ``airframes-A-B`` running ``quadswarm airframe --instances A-B``
    (``sitl.vehicle.host``), healthy when instance A answers (a host opens every vehicle
    before it serves any); 1 (the default) is one ``airframe-I`` per aircraft.
    """
    if autopilot is not None:
        if airframes_per_process != 1:
            raise ValueError(f"--airframes-per-process: the --autopilot {autopilot} airframes "
                             "run the simulator backend, one process per aircraft")
        return autopilot_services(
            scenario_file, autopilot, swarm=swarm, image=image, zenoh_image=zenoh_image,
            scenario_path=scenario_path, scenario_dir_host=scenario_dir_host,
            router_config=router_config, router_config_host=router_config_host,
            base_port=base_port, zenoh_port=zenoh_port, out_path=out_path, auth=auth,
            secrets_path=secrets_path, autopilot_image=autopilot_image,
            autopilot_bin=autopilot_bin, autopilot_file_host=autopilot_file_host)
    scenario_arg, n = _scenario_arg(scenario_file, scenario_path)
    plan = ports.PortPlan(base_port=base_port)
    zenoh_image = zenoh_image or f"eclipse/zenoh:{zenoh_version()}"
    bp = ("--base-port", str(base_port)) if base_port is not None else ()
    key_env: dict[str, str]
    key_vol: tuple[str, ...] = ()
    key_sec: tuple[str, ...] = ()
    sp = secrets_path.rstrip("/")
    if signing_key_file:
        key_env = {"QUADSWARM_SIGNING_KEY_FILE": SIGNING_KEY_MOUNT}
        key_vol = (f"{signing_key_file}:{SIGNING_KEY_MOUNT}:ro",)
    elif auth:
        key_env = {"QUADSWARM_SIGNING_KEY_FILE": f"{sp}/{SIGNING_KEY_NAME}"}
        key_sec = (SIGNING_KEY_NAME,)
    else:  # unsigned unless the operator passes a key (hex/base64) at `up` time
        key_env = {"QUADSWARM_SIGNING_KEY": ""}
    rt = {"QUADSWARM_REALTIME": "1" if realtime else "0"}
    scen_vol = (f"{scenario_dir_host}:{scenario_path}:ro",)

    if auth:
        router_config = f"{sp}/{ROUTER_CONFIG_SECRET}"
    router = Service(
        name=ROUTER, image=zenoh_image, entrypoint="zenohd", build=False, hostname=ROUTER,
        command=("--config", router_config),
        local_command=("router", "--config", router_config),
        ports=(f"{zenoh_port}:{zenoh_port}/tcp",),
        volumes=() if auth else (f"{router_config_host}:{router_config}:ro",),
        restart="unless-stopped",
        secrets=(ROUTER_CONFIG_SECRET, ZENOH_USERS_NAME) if auth else (),
    )
    out = [router]
    if not isinstance(airframes_per_process, int) or not 1 <= airframes_per_process <= n:
        raise ValueError(f"--airframes-per-process {airframes_per_process!r}: need a whole "
                         f"number in 1..{n} (the scenario's aircraft)")
    groups = airframe_groups(n, airframes_per_process)
    for group in groups:
        i = group[0]
        name = group_name(group)
        which = (("--instance", str(i)) if airframes_per_process == 1 else
                 ("--instances", f"{group[0]}-{group[-1]}"))
        cmd = ("airframe", *which, "--scenario", scenario_arg,
               "--ground-host", GROUND, "--bind-host", "0.0.0.0", *bp)
        out.append(Service(
            name=name, image=image, hostname=name, command=cmd, local_command=cmd,
            environment={**rt, **key_env}, volumes=scen_vol + key_vol,
            healthcheck=("health", "--port", str(plan.offboard_local(i)),
                         "--timeout", f"{HEALTH_PROBE_TIMEOUT_S:g}"),
            restart="on-failure", secrets=key_sec, instances=tuple(group),
        ))
    gcmd = ("ground", "--scenario", scenario_arg, "--bind", "0.0.0.0", "--out", out_path, *bp)
    out.append(Service(
        name=GROUND, image=image, hostname=GROUND, command=gcmd, local_command=gcmd,
        environment={"QUADSWARM_SWARM": swarm, "QUADSWARM_ZENOH_MODE": "client",
                     "QUADSWARM_ZENOH_CONNECT": f"tcp/{ROUTER}:{zenoh_port}",
                     **rt, "QUADSWARM_DURATION": "", **key_env,
                     **({"QUADSWARM_ZENOH_CONFIG": f"{sp}/{GROUND_ZENOH_SECRET}"}
                        if auth else {})},
        ports=tuple(f"{p}:{p}/udp" for p in (plan.offboard_remote(i) for i in range(n))),
        volumes=scen_vol + key_vol + (f"{OUT_VOLUME}:{out_path}",),
        depends_on=((ROUTER, "service_started"),
                    *((group_name(g), "service_healthy") for g in groups)),
        secrets=key_sec + ((GROUND_ZENOH_SECRET,) if auth else ()),
    ))
    return out


# -- autopilot in the loop ----------------------------------------------------------------

#: the images users of these autopilots already run (docs/autopilot-in-the-loop.md): PX4
#: SITL built in ``/root/Firmware`` (jonasvautherin/px4-gazebo-headless, the image of MAVSDK's
#: examples), ArduPilot SITL built in ``/ardupilot`` (radarku/ardupilot-sitl); the binary
#: paths are those images' build locations, not checked here (no image could be pulled)
DEFAULT_AUTOPILOT_IMAGE = {"px4": "jonasvautherin/px4-gazebo-headless:1.14.3",
                           "ardupilot": "radarku/ardupilot-sitl:latest"}
DEFAULT_AUTOPILOT_BIN = {"px4": "/root/Firmware/build/px4_sitl_default/bin/px4",
                         "ardupilot": "/ardupilot/build/sitl/bin/arducopter"}
#: where our airframe / parameter file goes in the autopilot's container
ARDUPILOT_PARAM_MOUNT = "/quadswarm/quadswarm-plus.parm"


def _autopilot_file_mount(autopilot: str, autopilot_bin: str) -> str:
    """PX4: our airframe inside the build's ROMFS (rcS reads
    ``etc/init.d-posix/airframes/4100_*``); ArduPilot: the ``--defaults`` file."""
    from pathlib import PurePosixPath

    from ground.ops import autopilots as ap

    if autopilot == "px4":
        etc = PurePosixPath(autopilot_bin).parent.parent / "etc"
        return str(etc / "init.d-posix" / "airframes" / ap.PX4_AIRFRAME_FILE.name)
    return ARDUPILOT_PARAM_MOUNT


def autopilot_services(scenario_file: str | Path, autopilot: str, *, swarm: str = "default",
                       image: str = DEFAULT_IMAGE, zenoh_image: str | None = None,
                       scenario_path: str = SCENARIO_MOUNT,
                       scenario_dir_host: str = "../scenarios",
                       router_config: str = ROUTER_CONFIG_MOUNT,
                       router_config_host: str = "./zenoh-router.json5",
                       base_port: int | None = None, zenoh_port: int = ZENOH_PORT,
                       out_path: str = OUT_MOUNT, auth: bool = True,
                       secrets_path: str = SECRETS_MOUNT, autopilot_image: str | None = None,
                       autopilot_bin: str | None = None,
                       autopilot_file_host: str | None = None) -> list[Service]:
    """The swarm with a stock autopilot per aircraft (``quadswarm compose --autopilot``).

    ``zenoh-router`` as without; ``ground`` runs ``quadswarm ground --autopilot X`` on
    127.0.0.1; every ``airframe-I`` (``--backend X --start landed``) and its autopilot
    ``px4-I`` / ``ardupilot-I`` (``autopilot_image``, ``autopilot_bin`` its binary there, the
    argv and environment of :mod:`ground.ops.autopilots`) share the ground's network
    namespace (``network_mode: service:ground``): PX4's onboard link sends to 127.0.0.1
    (px4-rc.mavlink) and ArduPilot takes IPv4 numbers only (Socket.cpp), so everything meets
    on loopback with PX4's / ArduPilot's own per-instance ports, as on one host.
    ``autopilot_file_host``: our airframe (PX4) or parameter file (ArduPilot), relative to
    the compose file, mounted read-only. MAVLink is unsigned (stock autopilots start
    without a key); Zenoh authentication stays.
    """
    from ground.ops import autopilots as ap
    from ground.ops.vehicle import airframe_config_from_scenario
    from ground.scenario.loader import load_scenario
    from sitl.model.quaternion import euler_from_quat

    if autopilot not in ap.AUTOPILOTS:
        raise ValueError(f"autopilot must be one of {', '.join(ap.AUTOPILOTS)}, "
                         f"got {autopilot!r}")
    if autopilot == "px4" and base_port is not None:
        raise ValueError("--autopilot px4: PX4 sends instance I's MAVLink to UDP 14540+I "
                         "(px4-rc.mavlink): not with --base-port")
    scenario_arg, n = _scenario_arg(scenario_file, scenario_path)
    if autopilot == "px4" and n > ap.PX4_MAX_INSTANCE + 1:
        raise ValueError(f"--autopilot px4: {n} aircraft, at most {ap.PX4_MAX_INSTANCE + 1} "
                         "(px4-rc.mavlink sends every instance above 9 to UDP 14549)")
    plan = ports.PortPlan(base_port=base_port)
    zenoh_image = zenoh_image or f"eclipse/zenoh:{zenoh_version()}"
    autopilot_image = autopilot_image or DEFAULT_AUTOPILOT_IMAGE[autopilot]
    autopilot_bin = autopilot_bin or DEFAULT_AUTOPILOT_BIN[autopilot]
    if autopilot_file_host is None:
        autopilot_file_host = ("./px4/4100_quadswarm_plus" if autopilot == "px4"
                               else "./ardupilot/quadswarm-plus.parm")
    file_mount = _autopilot_file_mount(autopilot, autopilot_bin)
    bp = ("--base-port", str(base_port)) if base_port is not None else ()
    sp = secrets_path.rstrip("/")
    scen_vol = (f"{scenario_dir_host}:{scenario_path}:ro",)
    # the vehicles' initial yaw (ArduPilot's --home heading), from the scenario itself
    scenario = load_scenario(scenario_file, check=False)
    netns = f"service:{GROUND}"
    if auth:
        router_config = f"{sp}/{ROUTER_CONFIG_SECRET}"
    out = [Service(
        name=ROUTER, image=zenoh_image, entrypoint="zenohd", build=False, hostname=ROUTER,
        command=("--config", router_config),
        local_command=("router", "--config", router_config),
        ports=(f"{zenoh_port}:{zenoh_port}/tcp",),
        volumes=() if auth else (f"{router_config_host}:{router_config}:ro",),
        restart="unless-stopped",
        secrets=(ROUTER_CONFIG_SECRET, ZENOH_USERS_NAME) if auth else ())]
    gcmd = ("ground", "--autopilot", autopilot, "--scenario", scenario_arg, "--bind",
            "127.0.0.1", "--out", out_path, *bp)
    out.append(Service(
        name=GROUND, image=image, hostname=GROUND, command=gcmd, local_command=gcmd,
        environment={"QUADSWARM_SWARM": swarm, "QUADSWARM_ZENOH_MODE": "client",
                     "QUADSWARM_ZENOH_CONNECT": f"tcp/{ROUTER}:{zenoh_port}",
                     "QUADSWARM_DURATION": "",
                     **({"QUADSWARM_ZENOH_CONFIG": f"{sp}/{GROUND_ZENOH_SECRET}"}
                        if auth else {})},
        volumes=scen_vol + (f"{OUT_VOLUME}:{out_path}",),
        depends_on=((ROUTER, "service_started"),),
        secrets=(GROUND_ZENOH_SECRET,) if auth else ()))
    for i in range(n):
        name = f"airframe-{i}"
        cmd = ("airframe", "--instance", str(i), "--scenario", scenario_arg, "--backend",
               autopilot, "--start", "landed", "--bind-host", "127.0.0.1")
        out.append(Service(
            name=name, image=image, command=cmd, local_command=cmd, volumes=scen_vol,
            network_mode=netns, depends_on=((GROUND, "service_started"),),
            restart="on-failure"))
        if autopilot == "px4":
            ac = ap.px4_command(autopilot_bin, i, f"/tmp/px4-rootfs-{i}",
                                str(Path(file_mount).parent.parent.parent))
        else:
            cfg = airframe_config_from_scenario(scenario, i)
            yaw = float(euler_from_quat(cfg.initial_state[6:10].copy())[2])
            ac = ap.ardupilot_command(autopilot_bin, i, ".", ground_port=plan.offboard_remote(i),
                                      home=cfg.home, yaw_rad=yaw, param_file=file_mount)
        out.append(Service(
            name=ac.name, image=autopilot_image, entrypoint=ac.argv[0], set_entrypoint=True,
            build=False, command=ac.argv[1:], local_command=ac.argv,
            literal_environment=dict(ac.env), network_mode=netns,
            volumes=(f"{autopilot_file_host}:{file_mount}:ro",),
            depends_on=((name, "service_started"),), restart="on-failure"))
    return out


# -- YAML ---------------------------------------------------------------------------------

_PLAIN = re.compile(r"[A-Za-z_/.][A-Za-z0-9_./@+-]*")
_YAML11_WORDS = {"y", "n", "yes", "no", "on", "off", "true", "false", "null", "~"}


def _q(s: str) -> str:
    """A YAML scalar for ``s``: plain when unambiguous, else double-quoted (JSON syntax is a
    subset of YAML's double-quoted style)."""
    if _PLAIN.fullmatch(s) and s.lower() not in _YAML11_WORDS:
        return s
    return json.dumps(s)


def _flow(items: tuple[str, ...] | list[str]) -> str:
    return "[" + ", ".join(json.dumps(x) for x in items) + "]"


def compose_yaml(services: list[Service], *, header: str = "quadswarm compose --scenario paper",
                 build_context: str = "..", dockerfile: str = "docker/Dockerfile",
                 secrets_dir: str = SECRETS_DIR) -> str:
    """The compose file of ``services``: stable order, two-space indent, no anchors.

    ``header`` is the command that generated it (named in the do-not-edit comment);
    ``build_context`` / ``dockerfile`` locate the repository relative to the compose file;
    ``secrets_dir`` the directory of the secrets' files (relative to it).
    """
    lines = [
        f"# Generated by `{header}`.",
        "# Do not edit by hand: change the generator (ground/ops/compose.py) or its flags and",
        "# regenerate. Operator settings are QUADSWARM_* environment variables (README,",
        "# \"Docker compose\"), e.g. QUADSWARM_SWARM=alpha docker compose up",
        "services:",
    ]
    named_volumes: list[str] = []
    for s in services:
        lines.append(f"  {s.name}:")
        lines.append(f"    image: {_q(s.image)}")
        if s.build:
            lines += ["    build:", f"      context: {_q(build_context)}",
                      f"      dockerfile: {_q(dockerfile)}"]
        if s.hostname:
            lines.append(f"    hostname: {_q(s.hostname)}")
        if s.network_mode:
            lines.append(f"    network_mode: {_q(s.network_mode)}")
        if s.set_entrypoint:
            lines.append(f"    entrypoint: {_flow([s.entrypoint])}")
        lines.append(f"    command: {_flow(s.command)}")
        if s.environment or s.literal_environment:
            lines.append("    environment:")
            for k, v in s.environment.items():
                if "$" in v or "}" in v:  # would end or nest the interpolation
                    raise ValueError(f"{s.name}: {k}={v!r}: '$' and '}}' are not allowed")
                lines.append(f"      {k}: {_q('${' + k + ':-' + v + '}')}")
            for k, v in s.literal_environment.items():
                if "$" in v:
                    raise ValueError(f"{s.name}: {k}={v!r}: '$' is not allowed")
                lines.append(f"      {k}: {json.dumps(v)}")
        if s.ports:
            lines.append("    ports:")
            lines += [f"      - {json.dumps(p)}" for p in s.ports]
        if s.volumes:
            lines.append("    volumes:")
            for v in s.volumes:
                lines.append(f"      - {_q(v)}")
                src = v.split(":", 1)[0]
                if not src.startswith((".", "/", "~", "$")) and src not in named_volumes:
                    named_volumes.append(src)
        if s.healthcheck:
            lines += ["    healthcheck:",
                      f"      test: {_flow(['CMD', s.entrypoint, *s.healthcheck])}",
                      f"      interval: {HEALTH_INTERVAL}",
                      f"      timeout: {HEALTH_TIMEOUT}",
                      f"      retries: {HEALTH_RETRIES}",
                      f"      start_period: {HEALTH_START_PERIOD}"]
        if s.depends_on:
            lines.append("    depends_on:")
            for dep, cond in s.depends_on:
                lines += [f"      {dep}:", f"        condition: {cond}"]
        if s.secrets:
            lines.append("    secrets:")
            lines += [f"      - {_q(x)}" for x in s.secrets]
        lines.append(f"    restart: {_q(s.restart)}")
    if named_volumes:
        lines.append("volumes:")
        lines += [f"  {v}: {{}}" for v in named_volumes]
    used = [x for x in DEPLOYMENT_SECRETS if any(x in s.secrets for s in services)]
    if used:
        lines.append("secrets:")
        for x in used:
            lines += [f"  {_q(x)}:", f"    file: {_q(secrets_dir.rstrip('/') + '/' + x)}"]
    return "\n".join(lines) + "\n"


#: the override file shipped next to docker/compose.yaml
ROUTER_OVERRIDE_FILE = DOCKER_DIR / "compose.router.yaml"


def router_override_yaml(services: list[Service], *, header: str = "quadswarm compose "
                         "--scenario paper --router-override docker/compose.router.yaml",
                         build_context: str = "..",
                         dockerfile: str = "docker/Dockerfile") -> str:
    """A compose override file that runs the router service as ``quadswarm router`` in the
    swarm's own image (its ``local_command``: zenoh-python in router mode from the same
    config), for machines where the router image cannot be pulled:
    ``docker compose -f compose.yaml -f compose.router.yaml up``. Only the router changes;
    its ports, secrets and mounts stay those of the main file."""
    router = next(s for s in services if s.name == ROUTER)
    image = next(s.image for s in services if s.build)
    lines = [
        f"# Generated by `{header}`.",
        "# Where the router image cannot be pulled: the zenoh-router service runs",
        "# `quadswarm router` (zenoh-python, router mode, the same config) in the swarm's image.",
        "#   docker compose -f docker/compose.yaml -f docker/compose.router.yaml up ...",
        "services:",
        f"  {router.name}:",
        f"    image: {_q(image)}",
        "    build:", f"      context: {_q(build_context)}", f"      dockerfile: {_q(dockerfile)}",
        f"    entrypoint: {_flow(['quadswarm'])}",
        f"    command: {_flow(router.local_command)}",
    ]
    return "\n".join(lines) + "\n"


# -- command line -------------------------------------------------------------------------


def add_compose_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", required=True, help="scenario name, TOML path or sphere-N")
    p.add_argument("--out", type=Path, default=None,
                   help="write the compose file here (default: stdout)")
    p.add_argument("--swarm", default="default",
                   help="default of QUADSWARM_SWARM (the Zenoh key space's swarm name)")
    p.add_argument("--image", default=DEFAULT_IMAGE, help="image of the quadswarm services")
    p.add_argument("--zenoh-image", default=None,
                   help="router image (default eclipse/zenoh:<zenoh-python version>)")
    p.add_argument("--base-port", type=int, default=None,
                   help="one UDP port scheme for all instances (protocol.ports)")
    p.add_argument("--realtime", action="store_true",
                   help="default of QUADSWARM_REALTIME: wall-clock pacing, no lockstep")
    p.add_argument("--signing-key-file", default=None, metavar="HOST_PATH",
                   help="mount this key read-only and sign every MAVLink link")
    p.add_argument("--auth", choices=["on", "off"], default="on",
                   help="generate the deployment's secrets (signing key, Zenoh users and "
                        "access rules) in secrets/ next to the compose file (default on)")
    p.add_argument("--secrets-path", default=SECRETS_MOUNT, metavar="DIR",
                   help="where the processes see the secrets (default /run/secrets, compose's "
                        "mount point; a host directory for processes run without Docker)")
    p.add_argument("--router-override", type=Path, default=None, metavar="PATH",
                   help="also write the override file that runs the router as `quadswarm "
                        "router` in the swarm's image (where the router image cannot be "
                        "pulled; docker/compose.router.yaml beside the shipped file)")
    p.add_argument("--autopilot", choices=["px4", "ardupilot"], default=None,
                   help="a stock PX4 / ArduPilot SITL container per aircraft between its "
                        "airframe and the ground (docs/autopilot-in-the-loop.md)")
    p.add_argument("--px4-image", default=DEFAULT_AUTOPILOT_IMAGE["px4"],
                   help="--autopilot px4: image with a PX4 SITL build (default %(default)s)")
    p.add_argument("--ardupilot-image", default=DEFAULT_AUTOPILOT_IMAGE["ardupilot"],
                   help="--autopilot ardupilot: image with an ArduCopter SITL build "
                        "(default %(default)s)")
    p.add_argument("--autopilot-bin", default=None, metavar="PATH",
                   help="the autopilot's binary inside its image (default "
                        f"{DEFAULT_AUTOPILOT_BIN['px4']} for PX4, "
                        f"{DEFAULT_AUTOPILOT_BIN['ardupilot']} for ArduPilot)")
    p.add_argument("--airframes-per-process", type=per_process_arg, default=None,
                   metavar="K|auto",
                   help="one airframe service per K consecutive instances (quadswarm airframe "
                        "--instances; default 1: one per aircraft; auto: ceil(N / (the "
                        "cores - 1) of the machine that generates the file))")
    p.add_argument("--scenario-dir", default=None, metavar="HOST_DIR",
                   help="mount source of /scenarios (default: the scenario's directory, "
                        "relative to the output file's directory, or docker/ for stdout)")


def _header(args: argparse.Namespace) -> str:
    parts = ["quadswarm compose", "--scenario", args.scenario]
    for flag, value, default in (("--swarm", args.swarm, "default"),
                                 ("--image", args.image, DEFAULT_IMAGE),
                                 ("--zenoh-image", args.zenoh_image, None),
                                 ("--base-port", args.base_port, None),
                                 ("--signing-key-file", args.signing_key_file, None),
                                 ("--scenario-dir", args.scenario_dir, None),
                                 ("--secrets-path", args.secrets_path, SECRETS_MOUNT),
                                 ("--autopilot", getattr(args, "autopilot", None), None),
                                 ("--px4-image", getattr(args, "px4_image", None),
                                  DEFAULT_AUTOPILOT_IMAGE["px4"]),
                                 ("--ardupilot-image", getattr(args, "ardupilot_image", None),
                                  DEFAULT_AUTOPILOT_IMAGE["ardupilot"]),
                                 ("--autopilot-bin", getattr(args, "autopilot_bin", None),
                                  None)):
        if value != default and value is not None:
            parts += [flag, str(value)]
    per = getattr(args, "airframes_per_process", None)
    if per not in (None, 1):
        parts += ["--airframes-per-process", str(per)]
    if args.realtime:
        parts.append("--realtime")
    if args.auth == "off":
        parts += ["--auth", "off"]
    return " ".join(parts)


def main_compose(args: argparse.Namespace) -> int:
    from ground.scenario.loader import load_scenario

    base = (args.out.resolve().parent if args.out is not None else DOCKER_DIR)
    scen_dir = args.scenario_dir
    if scen_dir is None:
        s = load_scenario(args.scenario)
        src_dir = Path(s.source).resolve().parent if s.source else REPO_ROOT / "scenarios"
        scen_dir = os.path.relpath(src_dir, base)
        if not scen_dir.startswith("."):
            scen_dir = "./" + scen_dir
    context = os.path.relpath(REPO_ROOT, base)
    autopilot = getattr(args, "autopilot", None)
    extra: dict = {}
    if autopilot is not None:
        from ground.ops import autopilots as ap

        if args.signing_key_file:  # (--realtime is implied: the ground's autopilot mode)
            print(f"quadswarm compose: --autopilot {autopilot}: MAVLink to a stock autopilot "
                  "is unsigned (it starts without a key): not with --signing-key-file",
                  file=sys.stderr)
            return 2
        own = ap.PX4_AIRFRAME_FILE if autopilot == "px4" else ap.ARDUPILOT_PARAM_FILE
        extra = {"autopilot": autopilot, "autopilot_bin": args.autopilot_bin,
                 "autopilot_image": args.px4_image if autopilot == "px4"
                 else args.ardupilot_image, "autopilot_file_host": _rel(own, base)}
    per = getattr(args, "airframes_per_process", None)
    if per is not None:
        extra["airframes_per_process"] = per
        if per != 1:
            from ground.scenario.loader import load_scenario

            try:
                extra["airframes_per_process"] = resolve_per_process(
                    per, load_scenario(args.scenario).n_aircraft)
            except ValueError as exc:
                print(f"quadswarm compose: {exc}", file=sys.stderr)
                return 2
    try:
        services = compose_services(args.scenario, swarm=args.swarm, image=args.image,
                                    zenoh_image=args.zenoh_image, scenario_dir_host=scen_dir,
                                    router_config_host=_rel(ROUTER_CONFIG_FILE, base),
                                    base_port=args.base_port, realtime=args.realtime,
                                    signing_key_file=args.signing_key_file,
                                    auth=args.auth == "on", secrets_path=args.secrets_path,
                                    **extra)
    except ValueError as exc:
        print(f"quadswarm compose: {exc}", file=sys.stderr)
        return 2
    n_airframes = sum(len(s.instances) if s.instances else 1 for s in services
                      if s.name.startswith(("airframe-", "airframes-")))
    text = compose_yaml(services, header=_header(args), build_context=context,
                        dockerfile=os.path.relpath(DOCKER_DIR / "Dockerfile", REPO_ROOT))
    if args.auth == "on":
        from ground.ops.secrets import write_deployment_secrets

        sdir = base / SECRETS_DIR
        try:
            written = write_deployment_secrets(sdir, n_airframes,
                                               secrets_path=args.secrets_path)
        except (FileExistsError, OSError) as exc:
            print(f"quadswarm compose: secrets: {exc}", file=sys.stderr)
            return 2
        if written and os.geteuid() == 0:  # the image's user must read them (0600)
            for f in (sdir, *written):
                os.chown(f, IMAGE_UID, IMAGE_UID)
        print(f"quadswarm compose: secrets in {sdir}: "
              f"{'generated ' + str(len(written)) if written else 'kept (delete to rotate)'}",
              file=sys.stderr)
    if args.router_override is not None:
        obase = args.router_override.resolve().parent
        otext = router_override_yaml(
            services, header=_header(args) + f" --router-override {args.router_override}",
            build_context=os.path.relpath(REPO_ROOT, obase),
            dockerfile=os.path.relpath(DOCKER_DIR / "Dockerfile", REPO_ROOT))
        args.router_override.parent.mkdir(parents=True, exist_ok=True)
        args.router_override.write_text(otext)
        print(f"wrote {args.router_override}", file=sys.stderr)
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
        print(f"wrote {args.out} ({n_airframes} airframes)", file=sys.stderr)
    return 0


def _rel(path: Path, base: Path) -> str:
    r = os.path.relpath(path, base)
    return r if r.startswith(".") else "./" + r


__all__ = ["DEFAULT_AUTOPILOT_BIN", "DEFAULT_AUTOPILOT_IMAGE", "Service", "autopilot_services",
           "compose_services", "compose_yaml", "router_override_yaml",
           "zenoh_version", "main_compose", "add_compose_arguments"]
