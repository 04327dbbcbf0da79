"""The stock autopilots in the loop: where their binaries are, what is missing, and the
command line of each instance (``quadswarm run --autopilot``, ``quadswarm compose
--autopilot``; docs/autopilot-in-the-loop.md).

``QUADSWARM_PX4_BIN`` names PX4's ``build/px4_sitl_default/bin/px4``, ``QUADSWARM_ARDUPILOT_BIN``
ArduPilot's ``arducopter`` SITL binary. :func:`missing` says, one sentence per item, what is
missing before anything starts; :func:`px4_command` / :func:`ardupilot_command` are the
argv, environment and working directory of instance ``I``, derived from the autopilots' own
sources (no binary could be run on the machine this was written on):

PX4-Autopilot
    ``platforms/posix/src/px4/common/main.cpp`` (``px4 [-d] [-i I] [-w DIR] [ROOTFS/etc]``:
    ``-d`` no pxh shell, ``-w`` the working directory, the positional data path symlinked as
    ``etc`` there unless ``etc`` is already a directory, ``etc/init.d-posix/rcS`` run from
    it), ``ROMFS/px4fmu_common/init.d-posix/rcS`` (v1.16: ``PX4_SYS_AUTOSTART`` picks the
    airframe ``etc/init.d-posix/airframes/<id>_*``; ``MAV_SYS_ID = I + 1``),
    ``px4-rc.simulator`` (``simulator_mavlink start -c 4560+I`` unless ``PX4_SIMULATOR`` is
    ``sihsim`` / ``gz``, ``SIM_GZ_EN`` is 1, the model is jMAVSim's, or ``PX4_SIM_HOSTNAME``
    / ``PX4_SIM_HOST_ADDR`` name another host), ``px4-rc.mavlink`` (the onboard link binds
    14580+I and sends to 127.0.0.1:14540+I; every instance above 9 sends to 14549) and
    ``Tools/simulation/sitl_multiple_run.sh`` (one working directory per instance).
ArduPilot
    ``libraries/AP_HAL_SITL/SITL_cmdline.cpp`` (``--model JSON:ADDR``, ``-I N`` adds 10 N to
    every port, so SIM_JSON sends to 9002+10 I; ``--defaults FILE``; ``--serial0 DEVICE``;
    ``--sysid ID`` sets MAV_SYSID; ``--home LAT,LON,ALT,HDG``; eeprom and logs in the working
    directory) and ``libraries/AP_HAL/utility/Socket.cpp`` (addresses go through
    ``inet_addr``: IPv4 numbers, no host names); ``--model JSON:127.0.0.1`` is the model
    ``sim_vehicle.py`` users give (docs/ardupilot.md).
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from protocol import ports

REPO_ROOT = Path(__file__).resolve().parents[2]
AUTOPILOTS = ("px4", "ardupilot")
PX4_BIN_ENV = "QUADSWARM_PX4_BIN"
ARDUPILOT_BIN_ENV = "QUADSWARM_ARDUPILOT_BIN"
BIN_ENV = {"px4": PX4_BIN_ENV, "ardupilot": ARDUPILOT_BIN_ENV}
#: our airframe (docker/px4/4100_quadswarm_plus) and its SYS_AUTOSTART id
PX4_AUTOSTART = 4100
PX4_AIRFRAME_FILE = REPO_ROOT / "docker" / "px4" / "4100_quadswarm_plus"
ARDUPILOT_PARAM_FILE = REPO_ROOT / "docker" / "ardupilot" / "quadswarm-plus.parm"
#: px4-rc.mavlink: instances 0..9 send to 14540+I, all above to 14549
PX4_MAX_INSTANCE = 9
#: PX4's simulator TCP port (px4-rc.simulator) and ArduPilot's JSON port (SITL_cmdline.cpp)
PX4_SIM_TCP_BASE = 4560
ARDUPILOT_JSON_BASE = 9002
#: the PX4 environment that would pick another simulator or host (px4-rc.simulator) or
#: another airframe (rcS): never inherited
PX4_ENV_DROPPED_PREFIXES = ("PX4_SIM", "PX4_GZ_", "PX4_SYS_AUTOSTART", "PX4_HOME_")

_PX4_HOW = ("the px4 binary of a PX4 SITL build (PX4-Autopilot/build/px4_sitl_default/bin/px4, "
            "`make px4_sitl_default`)")
_ARDUPILOT_HOW = ("the arducopter binary of an ArduPilot SITL build (ardupilot/build/sitl/bin/"
                  "arducopter, `./waf configure --board sitl && ./waf copter`)")


def _binary_problems(var: str, value: str | None, how: str) -> tuple[Path | None, list[str]]:
    if not value:
        return None, [f"{var} is not set: set {var} to {how}"]
    p = Path(value)
    if not p.exists():
        return None, [f"{var}={value}: no such file; set {var} to {how}"]
    if not p.is_file() or not os.access(p, os.X_OK):
        return None, [f"{var}={value} is not an executable file: set {var} to {how} "
                      "(or chmod +x it)"]
    return p, []


def px4_etc_dir(px4_bin: Path) -> Path:
    """The ROMFS ``etc`` directory of a PX4 build: ``bin/../etc`` (main.cpp's
    ``PX4_BINARY_DIR/etc``; ``sitl_multiple_run.sh`` passes ``$build_path/etc``)."""
    return px4_bin.resolve().parent.parent / "etc"


def missing(autopilot: str, environ: Mapping[str, str] | None = None) -> list[str]:
    """Every item missing to run ``autopilot`` ("px4" or "ardupilot"), each a sentence that
    names the variable and what to set it to; empty when it can run."""
    env = os.environ if environ is None else environ
    if autopilot == "px4":
        out: list[str] = []
        exe, out = _binary_problems(PX4_BIN_ENV, env.get(PX4_BIN_ENV), _PX4_HOW)
        if exe is not None:
            rcs = px4_etc_dir(exe) / "init.d-posix" / "rcS"
            if not rcs.is_file():
                out.append(f"{PX4_BIN_ENV}={env[PX4_BIN_ENV]}: PX4's ROMFS is not next to it "
                           f"({rcs} is missing): set {PX4_BIN_ENV} to the bin/px4 of a complete "
                           "build (`make px4_sitl_default` writes build/px4_sitl_default/etc)")
            elif not (rcs.parent / "airframes").is_dir():
                out.append(f"{PX4_BIN_ENV}={env[PX4_BIN_ENV]}: {rcs.parent / 'airframes'} is "
                           "missing, so our airframe 4100_quadswarm_plus cannot be installed "
                           "(PX4 v1.13 or later keeps posix airframes there): set "
                           f"{PX4_BIN_ENV} to a newer build")
        if not os.access(PX4_AIRFRAME_FILE, os.R_OK):
            out.append(f"our PX4 airframe {PX4_AIRFRAME_FILE} is missing or unreadable: restore "
                       "it from the repository (git checkout docker/px4/4100_quadswarm_plus)")
        return out
    if autopilot == "ardupilot":
        _, out = _binary_problems(ARDUPILOT_BIN_ENV, env.get(ARDUPILOT_BIN_ENV), _ARDUPILOT_HOW)
        if not os.access(ARDUPILOT_PARAM_FILE, os.R_OK):
            out.append(f"our ArduCopter parameter file {ARDUPILOT_PARAM_FILE} is missing or "
                       "unreadable: restore it from the repository (git checkout "
                       "docker/ardupilot/quadswarm-plus.parm)")
        return out
    raise ValueError(f"autopilot must be one of {', '.join(AUTOPILOTS)}, got {autopilot!r}")


@dataclass(frozen=True)
class AutopilotCommand:
    """One autopilot process: ``argv``, the variables ``env`` sets over the inherited
    environment (after dropping the names starting with ``drop_prefixes``), its working
    directory ``cwd`` and the service name (``px4-I`` / ``ardupilot-I``)."""

    name: str
    argv: tuple[str, ...]
    env: dict[str, str] = field(default_factory=dict)
    cwd: str = "."
    drop_prefixes: tuple[str, ...] = ()

    def environment(self, base: Mapping[str, str] | None = None) -> dict[str, str]:
        """The process's whole environment over ``base`` (default: ours)."""
        src = os.environ if base is None else base
        out = {k: v for k, v in src.items() if not k.startswith(self.drop_prefixes)}
        out.update(self.env)
        return out


def px4_command(px4_bin: str, instance: int, workdir: str, etc_dir: str) -> AutopilotCommand:
    """PX4 SITL instance ``I`` flying our airframe on our simulator (TCP 4560+I on this host).

    ``-i I`` (main.cpp: instance, rcS: MAV_SYS_ID I+1, px4-rc.simulator: TCP 4560+I,
    px4-rc.mavlink: UDP 14580+I -> 14540+I), ``-d`` (no interactive shell: stdin is not a
    terminal), ``-w`` a per-instance working directory (sitl_multiple_run.sh: parameters,
    eeprom and logs stay apart), the ROMFS ``etc`` as data path; ``PX4_SYS_AUTOSTART=4100``
    (rcS) and no ``PX4_SIMULATOR`` / ``PX4_SIM_*`` / ``PX4_GZ_*`` (px4-rc.simulator then starts
    ``simulator_mavlink -c 4560+I`` on localhost, not SIH or Gazebo).
    """
    if not 0 <= instance <= PX4_MAX_INSTANCE:
        raise ValueError(f"PX4 instance {instance}: px4-rc.mavlink sends every instance above "
                         f"{PX4_MAX_INSTANCE} to UDP 14549, so at most "
                         f"{PX4_MAX_INSTANCE + 1} PX4 aircraft (instances 0..{PX4_MAX_INSTANCE})")
    return AutopilotCommand(
        name=f"px4-{instance}",
        argv=(str(px4_bin), "-i", str(instance), "-d", "-w", str(workdir), str(etc_dir)),
        # empty is unset for rcS / px4-rc.simulator (they test = "value" / -z / -n)
        env={"PX4_SYS_AUTOSTART": str(PX4_AUTOSTART), "PX4_SIMULATOR": "",
             "PX4_SIM_MODEL": "", "PX4_SIM_HOSTNAME": "", "PX4_SIM_HOST_ADDR": ""},
        cwd=str(workdir), drop_prefixes=PX4_ENV_DROPPED_PREFIXES)


def ardupilot_heading_deg(yaw_rad: float) -> float:
    """ArduPilot's ``--home`` heading (degrees clockwise from North, in [0, 360)) of a paper
    yaw (counter-clockwise from East: yaw 0 = heading 90)."""
    return (90.0 - math.degrees(yaw_rad)) % 360.0


def ardupilot_command(ardupilot_bin: str, instance: int, workdir: str, *,
                      ground_port: int, home: tuple[float, float, float],
                      yaw_rad: float = 0.0, param_file: str = str(ARDUPILOT_PARAM_FILE),
                      sim_address: str = "127.0.0.1",
                      ground_address: str = "127.0.0.1") -> AutopilotCommand:
    """ArduCopter SITL instance ``I`` on our JSON physics, its MAVLink to the ground agent.

    ``--model JSON:ADDR`` (SIM_JSON sends the servo packets to ADDR:9002+10 I, where
    ``quadswarm airframe --backend ardupilot --instance I`` listens), ``-I I`` (SITL_cmdline:
    10 I on every port), ``--defaults`` our ``quadswarm-plus.parm`` (frame, motor order,
    PWM range), ``--serial0 udpclient:ADDR:PORT`` (SERIAL0, the MAVLink console, sent to the
    ground agent's UDP port, as PX4's onboard link is), ``--sysid I+1`` (MAV_SYSID, our
    ``protocol.ports.system_id``), ``--home LAT,LON,ALT,HDG`` = the airframe's home
    (``sitl.vehicle.config.AirframeConfig.home``: SIM_JSON's positions are offsets from it)
    and the initial heading. Addresses must be IPv4 numbers (Socket.cpp: ``inet_addr``).
    """
    lat, lon, alt = (float(v) for v in home)
    hdg = ardupilot_heading_deg(yaw_rad)
    return AutopilotCommand(
        name=f"ardupilot-{instance}",
        argv=(str(ardupilot_bin), "--model", f"JSON:{sim_address}", "-I", str(instance),
              "--defaults", str(param_file),
              "--serial0", f"udpclient:{ground_address}:{int(ground_port)}",
              "--sysid", str(ports.system_id(instance)),
              "--home", f"{lat:.7f},{lon:.7f},{alt:.2f},{hdg:.1f}"),
        cwd=str(workdir))


def prepare_px4_workdir(px4_bin: str, workdir: Path) -> Path:
    """A fresh working directory for one PX4 instance with its own ``etc``: the build's ROMFS
    as symbolic links, with ``init.d-posix/airframes/4100_quadswarm_plus`` our airframe (a
    copy; an airframe of the build with the same id is left out). main.cpp takes an ``etc``
    that is a directory as it is, and rcS finds airframes as
    ``etc/init.d-posix/airframes/<SYS_AUTOSTART>_*``, so the build is never written to.
    Returns the ``etc`` directory (the data path of :func:`px4_command`)."""
    src = px4_etc_dir(Path(px4_bin))
    marker = workdir / ".quadswarm-px4"
    if workdir.exists() and marker.exists():  # ours from an earlier run: start from scratch
        shutil.rmtree(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    marker.write_text("a PX4 working directory made by quadswarm run --autopilot px4\n")
    etc = workdir / "etc"
    _link_tree(src, etc, ("init.d-posix", "airframes"))
    airframes = etc / "init.d-posix" / "airframes"
    for f in airframes.glob(f"{PX4_AUTOSTART}_*"):
        f.unlink()
    shutil.copyfile(PX4_AIRFRAME_FILE, airframes / PX4_AIRFRAME_FILE.name)
    return etc


def _link_tree(src: Path, dst: Path, descend: tuple[str, ...]) -> None:
    """``dst`` a directory of links to ``src``'s entries, but ``descend[0]`` which becomes a
    directory of its own, one level further down the same way."""
    dst.mkdir(parents=True, exist_ok=True)
    for entry in sorted(src.iterdir()):
        if descend and entry.name == descend[0] and entry.is_dir():
            _link_tree(entry, dst / entry.name, descend[1:])
        else:
            (dst / entry.name).symlink_to(entry.resolve())


__all__ = ["AUTOPILOTS", "ARDUPILOT_BIN_ENV", "ARDUPILOT_PARAM_FILE", "AutopilotCommand",
           "BIN_ENV", "PX4_AIRFRAME_FILE", "PX4_AUTOSTART", "PX4_BIN_ENV", "PX4_MAX_INSTANCE",
           "ardupilot_command", "ardupilot_heading_deg", "missing", "prepare_px4_workdir",
           "px4_command", "px4_etc_dir"]
