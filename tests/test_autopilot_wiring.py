"""Stock autopilots in the swarm (issue 13, deliver 3): what is missing, the autopilots'
command lines, ``quadswarm run --autopilot`` refusing before anything starts, the launcher
starting airframes / autopilots / ground, ``airframe --start landed`` and ``quadswarm compose
--autopilot`` with ``docker-compose config``.

No PX4 or ArduPilot binary exists here: where a process must stand in for one, it is a small
script of this file playing the binary's part (never our own code mocked)."""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ground import cli
from ground.ops import autopilots as ap
from ground.ops.compose import DEFAULT_AUTOPILOT_BIN, DEFAULT_AUTOPILOT_IMAGE, compose_services
from protocol.mavlink import DEFAULT_HOME

REPO = Path(__file__).resolve().parents[1]
QUADSWARM = [sys.executable, "-m", "ground.cli"]
PX4_HOW = ("the px4 binary of a PX4 SITL build (PX4-Autopilot/build/px4_sitl_default/bin/px4, "
           "`make px4_sitl_default`)")
AP_HOW = ("the arducopter binary of an ArduPilot SITL build (ardupilot/build/sitl/bin/"
          "arducopter, `./waf configure --board sitl && ./waf copter`)")


def _exe(path: Path, text: str = "#!/bin/sh\nexit 0\n") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    path.chmod(0o755)
    return path


def _px4_build(root: Path, *, etc: bool = True, airframes: bool = True) -> Path:
    """A directory laid out like PX4's build/px4_sitl_default (bin/px4, etc/init.d-posix)."""
    exe = _exe(root / "bin" / "px4")
    if etc:
        init = root / "etc" / "init.d-posix"
        init.mkdir(parents=True)
        (init / "rcS").write_text("#!/bin/sh\n")
        (init / "px4-rc.mavlink").write_text("#!/bin/sh\n")
        (root / "etc" / "init.d").mkdir()
        (root / "etc" / "init.d" / "rc.mc_defaults").write_text("#!/bin/sh\n")
        if airframes:
            (init / "airframes").mkdir()
            (init / "airframes" / "4001_gz_x500").write_text("# x500\n")
            (init / "airframes" / "4100_someone_elses").write_text("# same id\n")
    return exe


# -- what is missing ----------------------------------------------------------------------


def test_missing_px4_items(tmp_path: Path) -> None:
    assert ap.missing("px4", {}) == [f"QUADSWARM_PX4_BIN is not set: set QUADSWARM_PX4_BIN "
                                     f"to {PX4_HOW}"]
    nowhere = tmp_path / "nowhere" / "px4"
    assert ap.missing("px4", {"QUADSWARM_PX4_BIN": str(nowhere)}) == [
        f"QUADSWARM_PX4_BIN={nowhere}: no such file; set QUADSWARM_PX4_BIN to {PX4_HOW}"]
    plain = tmp_path / "plain" / "px4"
    plain.parent.mkdir()
    plain.write_text("not a program")
    plain.chmod(0o644)
    assert ap.missing("px4", {"QUADSWARM_PX4_BIN": str(plain)}) == [
        f"QUADSWARM_PX4_BIN={plain} is not an executable file: set QUADSWARM_PX4_BIN to "
        f"{PX4_HOW} (or chmod +x it)"]
    assert ap.missing("px4", {"QUADSWARM_PX4_BIN": str(tmp_path)})[0].endswith("(or chmod +x it)")
    bare = _px4_build(tmp_path / "bare", etc=False)
    rcs = (tmp_path / "bare" / "etc" / "init.d-posix" / "rcS").resolve()
    assert ap.missing("px4", {"QUADSWARM_PX4_BIN": str(bare)}) == [
        f"QUADSWARM_PX4_BIN={bare}: PX4's ROMFS is not next to it ({rcs} is missing): set "
        "QUADSWARM_PX4_BIN to the bin/px4 of a complete build (`make px4_sitl_default` writes "
        "build/px4_sitl_default/etc)"]
    old = _px4_build(tmp_path / "old", airframes=False)
    (item,) = ap.missing("px4", {"QUADSWARM_PX4_BIN": str(old)})
    assert "airframes is missing, so our airframe 4100_quadswarm_plus cannot be installed" in item
    good = _px4_build(tmp_path / "good")
    assert ap.missing("px4", {"QUADSWARM_PX4_BIN": str(good)}) == []


def test_missing_ardupilot_items(tmp_path: Path) -> None:
    assert ap.missing("ardupilot", {}) == [
        f"QUADSWARM_ARDUPILOT_BIN is not set: set QUADSWARM_ARDUPILOT_BIN to {AP_HOW}"]
    env = {"QUADSWARM_ARDUPILOT_BIN": str(tmp_path / "arducopter")}
    assert ap.missing("ardupilot", env) == [
        f"QUADSWARM_ARDUPILOT_BIN={tmp_path / 'arducopter'}: no such file; set "
        f"QUADSWARM_ARDUPILOT_BIN to {AP_HOW}"]
    (tmp_path / "arducopter").write_text("x")
    assert ap.missing("ardupilot", env)[0].endswith("is not an executable file: set "
                                                   f"QUADSWARM_ARDUPILOT_BIN to {AP_HOW} "
                                                   "(or chmod +x it)")
    (tmp_path / "arducopter").chmod(0o755)
    assert ap.missing("ardupilot", env) == []
    with pytest.raises(ValueError, match="px4, ardupilot"):
        ap.missing("betaflight", {})


def _clean_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if not k.startswith("QUADSWARM_")}


def _port_free(port: int, kind: int = socket.SOCK_STREAM) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def test_run_without_binaries_exits_2_and_starts_nothing(tmp_path: Path) -> None:
    out = tmp_path / "out"
    for autopilot, var, how in (("px4", "QUADSWARM_PX4_BIN", PX4_HOW),
                                ("ardupilot", "QUADSWARM_ARDUPILOT_BIN", AP_HOW)):
        r = subprocess.run([*QUADSWARM, "run", "--scenario", "paper", "--out", str(out),
                            "--autopilot", autopilot], capture_output=True, text=True,
                           timeout=120, cwd=REPO, env=_clean_env())
        assert r.returncode == 2, r.stderr
        assert r.stderr == (f"quadswarm run: --autopilot {autopilot}: cannot start, missing:\n"
                            f"  {var} is not set: set {var} to {how}\n")
        assert r.stdout == ""
        # the launcher makes out/ and out/logs before its first child: none was started
        assert not out.exists()


@pytest.mark.parametrize("argv, expect", [
    (["--link", "rotors"], "not with --link rotors"),
    (["--signing", "on"], "not with --signing on"),
    (["--signing-key-file", "/k"], "not with --signing-key-file"),
    (["--base-port", "30000"], "PX4 sends instance I's MAVLink to UDP 14540+I"),
])
def test_run_refuses_incompatible_options(tmp_path, capsys, monkeypatch, argv, expect) -> None:
    for k in list(os.environ):
        if k.startswith("QUADSWARM_"):
            monkeypatch.delenv(k)
    out = tmp_path / "out"
    assert cli.main(["run", "--scenario", "paper", "--out", str(out), "--autopilot", "px4",
                     *argv]) == 2
    assert expect in capsys.readouterr().err
    assert not out.exists()
    # the attitude link is what --autopilot implies: given explicitly, it is not a refusal
    assert cli.main(["run", "--scenario", "paper", "--out", str(out), "--autopilot", "px4",
                     "--link", "attitude"]) == 2
    assert "QUADSWARM_PX4_BIN is not set" in capsys.readouterr().err


def test_run_refuses_more_px4_aircraft_than_px4_has_ports(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("QUADSWARM_PX4_BIN", str(_px4_build(tmp_path / "b")))
    assert cli.main(["run", "--scenario", "sphere-12", "--out", str(tmp_path / "o"),
                     "--autopilot", "px4"]) == 2
    assert "12 aircraft, but PX4 sends every instance above 9 to UDP 14549" in (
        capsys.readouterr().err)


# -- command lines ------------------------------------------------------------------------


@pytest.mark.parametrize("i", [0, 3])
def test_px4_command(i: int) -> None:
    c = ap.px4_command("/b/bin/px4", i, f"/w/px4-{i}", f"/w/px4-{i}/etc")
    assert c.name == f"px4-{i}"
    assert c.argv == ("/b/bin/px4", "-i", str(i), "-d", "-w", f"/w/px4-{i}", f"/w/px4-{i}/etc")
    assert c.cwd == f"/w/px4-{i}"
    env = c.environment({"PATH": "/usr/bin", "PX4_SIM_MODEL": "gz_x500", "PX4_SIMULATOR": "gz",
                         "PX4_GZ_WORLD": "default", "PX4_SIM_HOST_ADDR": "10.0.0.9",
                         "PX4_HOME_LAT": "1", "PX4_SYS_AUTOSTART": "4001"})
    # SYS_AUTOSTART 4100 (rcS); nothing that picks Gazebo, SIH, jMAVSim or another host
    # (px4-rc.simulator: then simulator_mavlink -c 4560+I on localhost)
    assert env == {"PATH": "/usr/bin", "PX4_SYS_AUTOSTART": "4100", "PX4_SIMULATOR": "",
                   "PX4_SIM_MODEL": "", "PX4_SIM_HOSTNAME": "", "PX4_SIM_HOST_ADDR": ""}
    with pytest.raises(ValueError, match="14549"):
        ap.px4_command("/b/bin/px4", 10, "/w", "/w/etc")


@pytest.mark.parametrize("i, port, hdg", [(0, 14540, 90.0), (3, 14543, 0.0)])
def test_ardupilot_command(i: int, port: int, hdg: float) -> None:
    yaw = math.radians(90.0 - hdg)  # paper yaw: counter-clockwise from East
    c = ap.ardupilot_command("/a/arducopter", i, f"/w/ardupilot-{i}", ground_port=port,
                             home=DEFAULT_HOME, yaw_rad=yaw, param_file="/p.parm")
    lat, lon, alt = DEFAULT_HOME
    assert c.name == f"ardupilot-{i}" and c.cwd == f"/w/ardupilot-{i}" and c.env == {}
    assert c.argv == ("/a/arducopter", "--model", "JSON:127.0.0.1", "-I", str(i),
                      "--defaults", "/p.parm", "--serial0", f"udpclient:127.0.0.1:{port}",
                      "--sysid", str(i + 1), "--home", f"{lat:.7f},{lon:.7f},{alt:.2f},{hdg:.1f}")
    # SITL_cmdline.cpp: -I I adds 10 I: SIM_JSON sends to 9002 + 10 I, our backend's port
    from protocol.ardupilot_json import json_port

    assert json_port(i) == 9002 + 10 * i
    assert ap.ardupilot_heading_deg(0.0) == 90.0 and ap.ardupilot_heading_deg(math.pi) == 270.0
    assert ap.ardupilot_command("/a", 0, ".", ground_port=1, home=DEFAULT_HOME).argv[6] == str(
        ap.ARDUPILOT_PARAM_FILE)


def test_px4_workdir_overlays_our_airframe_on_the_build(tmp_path: Path) -> None:
    exe = _px4_build(tmp_path / "build")
    before = sorted(p.name for p in (tmp_path / "build/etc/init.d-posix/airframes").iterdir())
    work = tmp_path / "run" / "px4-0"
    etc = ap.prepare_px4_workdir(str(exe), work)
    assert etc == work / "etc" and etc.is_dir() and not etc.is_symlink()
    init = etc / "init.d-posix"
    assert (init / "rcS").is_symlink() and (init / "rcS").resolve() == (
        tmp_path / "build/etc/init.d-posix/rcS").resolve()
    assert (etc / "init.d").is_symlink()
    ours = init / "airframes" / "4100_quadswarm_plus"
    assert not ours.is_symlink() and ours.read_bytes() == ap.PX4_AIRFRAME_FILE.read_bytes()
    # rcS takes etc/init.d-posix/airframes/<SYS_AUTOSTART>_*: ours is the only 4100
    assert sorted(p.name for p in (init / "airframes").glob("4100_*")) == ["4100_quadswarm_plus"]
    assert (init / "airframes" / "4001_gz_x500").is_symlink()
    # the build is never written to; a second run starts from a fresh directory
    assert sorted(p.name for p in (tmp_path / "build/etc/init.d-posix/airframes").iterdir()) \
        == before
    (work / "parameters.bson").write_text("stale")
    ap.prepare_px4_workdir(str(exe), work)
    assert not (work / "parameters.bson").exists()


# -- the landed start ---------------------------------------------------------------------


def test_airframe_start_landed_below_the_scenario_position() -> None:
    from ground.ops.vehicle import airframe_config_from_args
    from sitl.model.quaternion import euler_from_quat

    parse = cli.build_parser().parse_args
    for i in range(6):
        given = airframe_config_from_args(parse(["airframe", "--scenario", "paper",
                                                 "--instance", str(i)]))
        landed = airframe_config_from_args(parse(["airframe", "--scenario", "paper",
                                                  "--instance", str(i), "--start", "landed"]))
        x0, x = given.initial_state, landed.initial_state
        assert x0[2] > 1.0  # the paper's aircraft start in the air
        np.testing.assert_allclose(x[0:3], [x0[0], x0[1], 0.0])
        np.testing.assert_array_equal(x[3:6], 0.0)
        np.testing.assert_array_equal(x[10:13], 0.0)
        e, e0 = euler_from_quat(x[6:10].copy()), euler_from_quat(x0[6:10].copy())
        np.testing.assert_allclose(e[:2], 0.0, atol=1e-12)
        assert math.isclose(e[2], e0[2], abs_tol=1e-12)
        assert math.isclose(float(np.linalg.norm(x[6:10])), 1.0)
        # everything else as without the flag
        assert landed.mass_kg == given.mass_kg and landed.home == given.home
    # the default is today's behaviour; the flag composes with --position
    d = parse(["airframe", "--scenario", "paper"])
    assert d.start == "scenario"
    c = airframe_config_from_args(parse(["airframe", "--position", "1,2,3", "--start",
                                         "landed"]))
    np.testing.assert_allclose(c.initial_state[0:3], [1.0, 2.0, 0.0])


# -- the launcher with stand-ins for the binaries -----------------------------------------

_STAND_IN = """#!{python}
# plays the autopilot binary's part: records how it was started, then reaches our simulator
# the way the real one would (PX4: TCP 4560+I; ArduPilot: a servo packet to UDP 9002+10 I)
import json, os, socket, sys, time
kind, port = {kind!r}, {port}
rec = {{"argv": sys.argv, "cwd": os.getcwd(), "env": {{k: v for k, v in os.environ.items()
       if k.startswith("PX4_")}}, "reached": False}}
deadline = time.monotonic() + 240
while time.monotonic() < deadline and not rec["reached"]:
    try:
        if kind == "px4":
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
        else:
            import struct
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.settimeout(1.0)
            s.sendto(struct.pack("<HHI16H", 18458, 1000, 1, *([1000] * 16)), ("127.0.0.1", port))
            rec["reply"] = s.recv(65536).decode()
        rec["reached"] = True
    except OSError:
        time.sleep(0.5)
open({record!r}, "w").write(json.dumps(rec))
"""


@pytest.mark.system
@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_run_starts_airframes_autopilots_and_ground(tmp_path: Path, autopilot: str) -> None:
    fixed = [(4560, socket.SOCK_STREAM), (14540, socket.SOCK_DGRAM)] if autopilot == "px4" \
        else [(9002, socket.SOCK_DGRAM), (14540, socket.SOCK_DGRAM)]
    if not all(_port_free(p, k) for p, k in fixed):
        pytest.skip(f"the autopilot's fixed ports {[p for p, _ in fixed]} are in use here")
    record = tmp_path / "record.json"
    if autopilot == "px4":
        exe = _px4_build(tmp_path / "build")
        port, var = 4560, "QUADSWARM_PX4_BIN"
    else:
        exe = tmp_path / "ardupilot" / "arducopter"
        port, var = 9002, "QUADSWARM_ARDUPILOT_BIN"
    _exe(exe, _STAND_IN.format(python=sys.executable, kind=autopilot, port=port,
                               record=str(record)))
    out = tmp_path / "out"
    env = {**_clean_env(), var: str(exe)}
    r = subprocess.run([*QUADSWARM, "run", "--scenario", "hover", "--out", str(out),
                        "--autopilot", autopilot, "--quiet", "--timeout", "300"],
                       capture_output=True, text=True, timeout=400, cwd=REPO, env=env)
    # the stand-in exits once it reached the airframe: the launcher stops everything
    assert r.returncode == 1, r.stderr
    assert f"stopped: {autopilot}-0 exited early with code 0" in r.stderr, r.stderr
    rec = json.loads(record.read_text())
    assert rec["reached"], rec
    work = out / "autopilots" / f"{autopilot}-0"
    assert Path(rec["cwd"]).resolve() == work.resolve()
    if autopilot == "px4":
        assert rec["argv"][1:] == ["-i", "0", "-d", "-w", str(work), str(work / "etc")]
        assert rec["env"]["PX4_SYS_AUTOSTART"] == "4100"
        assert (work / "etc/init.d-posix/airframes/4100_quadswarm_plus").is_file()
    else:
        assert rec["argv"][1:9] == ["--model", "JSON:127.0.0.1", "-I", "0", "--defaults",
                                    str(ap.ARDUPILOT_PARAM_FILE), "--serial0",
                                    "udpclient:127.0.0.1:14540"]
        state = json.loads(rec["reply"])
        assert state["position"][2] == 0.0  # NED: landed (hover starts in the air)
    run = json.loads((out / "run.json").read_text())
    assert run["autopilot"] == autopilot and run["signing"] is False
    assert set(run["exit_codes"]) == {"airframe-0", f"{autopilot}-0", "ground"}
    assert (out / "logs" / f"{autopilot}-0.log").exists()
    assert (out / "logs" / "airframe-0.log").exists()
    # every process is gone, the fixed ports are free again
    assert all(_port_free(p, k) for p, k in fixed)


# -- compose ------------------------------------------------------------------------------


def _by_name(services) -> dict:
    return {s.name: s for s in services}


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_compose_services_with_an_autopilot(autopilot: str) -> None:
    svc = compose_services("paper", autopilot=autopilot)
    names = [s.name for s in svc]
    assert names == ["zenoh-router", "ground",
                     *(n for i in range(6) for n in (f"airframe-{i}", f"{autopilot}-{i}"))]
    s = _by_name(svc)
    g = s["ground"]
    assert g.command == ("ground", "--autopilot", autopilot, "--scenario",
                         "/scenarios/paper.toml", "--bind", "127.0.0.1", "--out", "/out")
    assert g.depends_on == (("zenoh-router", "service_started"),)
    assert "QUADSWARM_SIGNING_KEY_FILE" not in g.environment  # unsigned MAVLink
    assert g.environment["QUADSWARM_ZENOH_CONFIG"].endswith("quadswarm-zenoh-ground.json5")
    for i in range(6):
        a, x = s[f"airframe-{i}"], s[f"{autopilot}-{i}"]
        assert a.command == ("airframe", "--instance", str(i), "--scenario",
                             "/scenarios/paper.toml", "--backend", autopilot, "--start",
                             "landed", "--bind-host", "127.0.0.1")
        assert a.network_mode == x.network_mode == "service:ground"
        assert a.depends_on == (("ground", "service_started"),)
        assert x.depends_on == ((f"airframe-{i}", "service_started"),)
        assert x.image == DEFAULT_AUTOPILOT_IMAGE[autopilot] and not x.build
        assert x.set_entrypoint and x.entrypoint == DEFAULT_AUTOPILOT_BIN[autopilot]
        if autopilot == "px4":
            etc = "/root/Firmware/build/px4_sitl_default/etc"
            assert x.command == ("-i", str(i), "-d", "-w", f"/tmp/px4-rootfs-{i}", etc)
            assert x.literal_environment["PX4_SYS_AUTOSTART"] == "4100"
            assert x.volumes == (f"./px4/4100_quadswarm_plus:{etc}/init.d-posix/airframes/"
                                 "4100_quadswarm_plus:ro",)
        else:
            assert x.command[:9] == ("--model", "JSON:127.0.0.1", "-I", str(i), "--defaults",
                                     "/quadswarm/quadswarm-plus.parm", "--serial0",
                                     f"udpclient:127.0.0.1:{14540 + i}", "--sysid")
            assert x.command[9] == str(i + 1)
            assert x.volumes == ("./ardupilot/quadswarm-plus.parm:"
                                 "/quadswarm/quadswarm-plus.parm:ro",)
    with pytest.raises(ValueError, match="not with --base-port"):
        compose_services("paper", autopilot="px4", base_port=30000)
    with pytest.raises(ValueError, match="at most 10"):
        compose_services("sphere-12", autopilot="px4")
    assert _by_name(compose_services("paper", autopilot="ardupilot", base_port=30000))[
        "ardupilot-2"].command[7] == "udpclient:127.0.0.1:30002"


def _docker_compose() -> str:
    exe = shutil.which("docker-compose")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("docker-compose is not installed, but CI is set (.ci/run installs it)")
        pytest.skip("docker-compose not installed (apt-get install docker-compose); "
                    "CI fails here instead")
    return exe


@pytest.mark.system
@pytest.mark.parametrize("autopilot, image", [("px4", None), ("ardupilot", "my/ardupilot:4.5")])
def test_docker_compose_config_of_the_autopilot_file(tmp_path: Path, autopilot, image) -> None:
    exe = _docker_compose()
    out = tmp_path / "compose.yaml"
    argv = ["compose", "--scenario", "paper", "--out", str(out), "--autopilot", autopilot]
    if image:
        argv += [f"--{autopilot}-image", image]
    assert cli.main(argv) == 0
    text = out.read_text()
    assert text.startswith(f"# Generated by `quadswarm compose --scenario paper --autopilot "
                           f"{autopilot}{f' --{autopilot}-image {image}' if image else ''}`.")
    r = subprocess.run([exe, "-f", str(out), "config"], capture_output=True, text=True,
                       timeout=60, env=_clean_env(), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    # docker-compose v1 prints YAML; its own interpreter has PyYAML (tests/test_compose.py)
    first = Path(exe).read_bytes()[:200].split(b"\n", 1)[0]
    try:
        import yaml

        conf = yaml.safe_load(r.stdout)
    except ImportError:
        if not first.startswith(b"#!") or b"python" not in first:
            pytest.skip(f"cannot parse docker-compose's output: {exe} is not a Python script")
        p = subprocess.run([*first[2:].decode().split(), "-c", "import sys, json, yaml; "
                            "json.dump(yaml.safe_load(sys.stdin), sys.stdout)"],
                           input=r.stdout, capture_output=True, text=True, timeout=60,
                           check=True)
        conf = json.loads(p.stdout)
    sv = conf["services"]
    assert sorted(sv) == sorted(["zenoh-router", "ground",
                                 *(f"{n}-{i}" for i in range(6) for n in ("airframe", autopilot))])
    x = sv[f"{autopilot}-3"]
    assert x["image"] == (image or DEFAULT_AUTOPILOT_IMAGE[autopilot])
    assert x["entrypoint"] == [DEFAULT_AUTOPILOT_BIN[autopilot]]
    assert x["network_mode"] == "service:ground"
    assert x["depends_on"] == {"airframe-3": {"condition": "service_started"}}
    assert sv["airframe-3"]["network_mode"] == "service:ground"
    assert sv["airframe-3"]["command"][-5:] == [autopilot, "--start", "landed", "--bind-host",
                                                "127.0.0.1"]
    assert sv["ground"]["command"][:3] == ["ground", "--autopilot", autopilot]
    src = (ap.PX4_AIRFRAME_FILE if autopilot == "px4" else ap.ARDUPILOT_PARAM_FILE)
    vol = x["volumes"][0]
    vol = vol if isinstance(vol, str) else f"{vol['source']}:{vol['target']}:ro"
    assert vol.split(":")[0] == str(src)
    if autopilot == "px4":
        assert x["environment"]["PX4_SYS_AUTOSTART"] == "4100"
        assert x["command"][:4] == ["-i", "3", "-d", "-w"]
    else:
        assert "--sysid" in x["command"] and x["command"][x["command"].index("--sysid") + 1] == "4"
    assert stat.S_IMODE((tmp_path / "secrets").stat().st_mode) == 0o700
