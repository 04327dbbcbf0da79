"""``quadswarm fuzz``: a million fuzzed MAVLink frames at a live airframe and a live ground.

Airframe target: two ``quadswarm airframe --scenario hover`` processes on free 127.0.0.1
ports, one clean and one fuzzed, get the same genuine lockstep commands from their clients;
between two steps the fuzzed one also gets its share of the frames of
:class:`ground.bench.fuzz_frames.FrameFuzzer`, from attacker sockets, from its genuine
client's socket and (with raw sockets, ``ground.bench.spoof``) with the genuine client's
address forged. Afterwards: the process is alive and answers, its step telemetry equals the
clean one's payload for payload, its writable parameters and armed state equal the clean
one's, and (signed) its ``QS_RX_OK`` exceeds the clean one's by no more than the genuine
re-sends (the excess is the count of accepted forgeries).

Ground target: a short lockstep swarm (``scenario``, default ``gentle``: 3 aircraft) is run
clean, then again with the frames sent at every ground agent's MAVLink port
(``--base-port`` scheme) while it runs (more runs until the frame budget is spent), half of
them from the airframe's own address (forged), replays included (the airframes' genuine
frames copied off the host's UDP traffic). Each fuzzed run must complete (exit 0) with
``log.csv`` equal to the clean run's byte for byte; the ground keeps no count of what it
accepted, so a fuzzed run whose log differs counts as an accepted forgery.

Frames that do not fit the receiver's socket buffer are dropped by the kernel: they count as
sent (the report also gives what each receiver counted as refused).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import tempfile
import time
from pathlib import Path

import numpy as np

from ground.bench.fuzz_frames import FrameFuzzer, kinds_table
from ground.bench.spoof import Sniffer, SpoofedSender
from protocol import ports
from protocol.mavlink import M
from protocol.params import PARAMS
from sitl.pytest_plugin import MavClient, free_base_port, payload, start_airframe, step_messages

#: lockstep steps of the airframe target (hover: 4 ms each); the frames are spread over them
AIRFRAME_STEPS = 400
#: one genuine command's wait before it is re-sent (the fuzz may overflow the socket buffer)
RESEND_WAIT_S = 0.5
MAX_RESENDS = 20
#: the ground target: scenario and simulated seconds of each run, most fuzzed runs
GROUND_SCENARIO = "gentle"
GROUND_DURATION_S = 3.0
MAX_GROUND_RUNS = 40
#: datagrams between two checks of the ground run's liveness (and of the pace)
GROUND_BURST_DATAGRAMS = 400
#: most frames per second at the ground ports (spread over start-up and the lockstep; the
#: two cores are shared with the swarm under test)
GROUND_RATE_FRAMES_S = 50_000
HOVER_CONTROL = 0.3  # collective of the hover-ish controls (no crash within the run)


def _key_file(d: Path, key: bytes) -> Path:
    p = d / "signing.key"
    p.write_text(key.hex())
    p.chmod(0o600)
    return p


def _attackers(n: int) -> list[socket.socket]:
    out = []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        out.append(s)
    return out


def _send(sock: socket.socket, data: bytes, addr) -> None:
    try:
        sock.sendto(data, addr)
    except OSError:  # buffer full, or a refused port reported by ICMP: the frame is lost
        pass


def _step_fuzzed(client: MavClient, t: int, c, fuzzer: FrameFuzzer) -> tuple[object, int]:
    """Send the genuine command of step ``t`` until the next ODOMETRY arrives."""
    resends = 0
    while True:
        fuzzer.note_genuine(client.actuators(t, c))
        try:
            return client.wait("ODOMETRY", RESEND_WAIT_S, lambda o: o.time_usec > t), resends
        except TimeoutError:
            resends += 1
            if resends > MAX_RESENDS:
                raise


def _armed(client: MavClient) -> bool:
    hb = client.wait("HEARTBEAT", 3.0)
    return bool(hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)


def _start_pair(d: Path, extra: tuple[str, ...], key: bytes | None):
    """The clean and the fuzzed airframe (each its own signing replay state: both are
    sysid 1 under one key); none left running if the second fails to start."""
    def start(name: str):
        state = ("--signing-state", str(d / f"{name}.streams.json")) if key else ()
        return start_airframe(*extra, *state, client_key=key, log_dir=d, quiet=True)

    clean = start("clean")
    try:
        return clean, start("fuzzed")
    except BaseException:
        clean.stop()
        raise


def fuzz_airframe(frames: int, *, signed: bool = True, seed: int = 0,
                  steps: int = AIRFRAME_STEPS, leak_genuine: bool = False) -> dict:
    """Fuzz a live airframe with ``frames`` frames (module docstring); returns the report.

    ``leak_genuine`` (the check of the checker): half way, one frame correctly signed with
    the genuine key (a PARAM_SET of QS_MASS) is sent from an attacker socket; the report
    must then show an accepted forgery and a changed state."""
    key = os.urandom(32) if signed else None
    rng = np.random.default_rng(seed)
    controls = np.clip(HOVER_CONTROL + 0.02 * rng.standard_normal((steps, 4)), 0, 1).tolist()
    with tempfile.TemporaryDirectory(prefix="quadswarm-fuzz-") as tmp:
        d = Path(tmp)
        extra = ("--signing-key-file", str(_key_file(d, key))) if signed else ()
        clean, fz = _start_pair(d, extra, key)
        attackers = _attackers(3)
        spoof = SpoofedSender.open()
        genuine_addr, spoofed = ("127.0.0.1", fz.client.port), 0
        try:
            fuzzer = FrameFuzzer("airframe", genuine_sysid=ports.GROUND_SYSTEM_ID,
                                 genuine_compid=ports.GROUND_COMPONENT_ID,
                                 target_sysid=fz.sysid, key=key, seed=seed)
            for a in (clean, fz):
                if a.client.arm().result != M.MAV_RESULT_ACCEPTED:
                    raise RuntimeError("the airframe refused to arm")
                a.client.log.clear()
            oc, of = clean.client.odometry(), fz.client.odometry()
            resends, t0 = 0, time.perf_counter()
            for k in range(steps):
                quota = frames * (k + 1) // steps
                while fuzzer.frames < quota:
                    fuzzer.time_us = of.time_usec
                    if spoof is not None and fuzzer.datagrams & 1:
                        spoof.sendto(fuzzer.datagram(), genuine_addr, fz.addr)
                        spoofed += 1
                    else:
                        sock = fz.client.sock if fuzzer.r.random() < 0.1 else \
                            attackers[fuzzer.datagrams % len(attackers)]
                        _send(sock, fuzzer.datagram(), fz.addr)
                if leak_genuine and k == steps // 2:
                    thief = MavClient(attackers[0], fz.addr, key=key)
                    thief.send(thief.mav.param_set_encode(fz.sysid, 1, b"QS_MASS", 0.75, 9))
                t = oc.time_usec
                clean.client.actuators(t, controls[k])
                oc = clean.client.wait("ODOMETRY", 3.0, lambda o, t=t: o.time_usec > t)
                of, n = _step_fuzzed(fz.client, of.time_usec, controls[k], fuzzer)
                resends += n
            wall = time.perf_counter() - t0
            alive = fz.proc.poll() is None
            sc = [payload(m) for m in step_messages(clean.client.log)]
            sf = [payload(m) for m in step_messages(fz.client.log)]
            armed = (_armed(clean.client), _armed(fz.client))
            pc, pf = clean.client.params(), fz.client.params()  # answers: alive
            writable = [p.name for p in PARAMS if p.writable]
            changed = [n for n in writable if pc.get(n) != pf.get(n)]
            forged = max(0, int(pf["QS_RX_OK"] - pc["QS_RX_OK"]) - resends) if signed else None
            return {
                "target": "airframe", "signed": signed, "frames_sent": fuzzer.frames,
                "datagrams_sent": fuzzer.datagrams, "spoofed_datagrams": spoofed,
                "wall_s": round(wall, 3),
                "frames_per_s": round(fuzzer.frames / wall), "steps": steps,
                "crashes": 0 if alive and fz.proc.poll() is None else 1,
                "accepted_forgeries": forged,
                "state_unchanged": sf == sc and not changed and armed[0] == armed[1]
                and of.time_usec == oc.time_usec,
                "telemetry_equal": sf == sc, "telemetry_messages": len(sf),
                "params_changed": changed, "armed_equal": armed[0] == armed[1],
                "genuine_resends": resends,
                "airframe_counters": {n: int(v) for n, v in pf.items()
                                        if n.startswith("QS_RX_") and v},
                "kinds": dict(kinds_table(fuzzer.counts)),
            }
        finally:
            for s in attackers:
                s.close()
            if spoof is not None:
                spoof.close()
            clean.stop()
            fz.stop()


def _udp_bound(port: int) -> bool:
    """Whether some process has bound UDP ``port`` on this host (read from /proc: a probe
    bind could race the ground's own bind)."""
    try:
        rows = Path("/proc/net/udp").read_text().splitlines()[1:]
    except OSError:  # not Linux: assume bound
        return True
    return any(int(r.split()[1].rsplit(":", 1)[1], 16) == port for r in rows)


def _ground_run(scenario: str, n: int, out: Path, key_file: Path | None, duration_s: float,
                fuzzers: list[FrameFuzzer] | None, budget: int) -> dict:
    """One lockstep run; with ``fuzzers`` fuzz the ground ports until it ends or ``budget``
    frames are sent, every other datagram (with raw sockets) from the airframe's own
    address. Returns ``rc``, ``frames``, ``spoofed`` (datagrams) and ``wall_s`` of fuzzing."""
    from ground.ops.launcher import Launcher

    base = free_base_port(n)
    extra = ["--signing-key-file", str(key_file)] if key_file else []
    la = Launcher(scenario, n, out, duration=duration_s, quiet=True, base_port=base,
                  extra_ground=list(extra), extra_airframe=list(extra), spin_us=0.0)
    la.start()
    res = {"frames": 0, "spoofed": 0, "captured": 0, "wall_s": 0.0}
    if fuzzers:
        attackers = _attackers(2)
        spoof, sniff = SpoofedSender.open(), Sniffer.open()
        genuine = {base + ports.BASE_LOCAL_OFFSET + i: (base + i, fuzzers[i]) for i in range(n)}
        ground = la.children["ground"]
        while ground.poll() is None and not all(_udp_bound(base + i) for i in range(n)):
            time.sleep(0.02)
        t0 = time.perf_counter()
        sent = 0
        try:
            while ground.poll() is None and sent < budget:
                ahead_s = sent / GROUND_RATE_FRAMES_S - (time.perf_counter() - t0)
                if ahead_s > 0:  # paced: the frames reach start-up and the lockstep alike
                    time.sleep(ahead_s)
                for sport, dport, data in sniff.poll() if sniff else ():
                    g = genuine.get(sport)
                    if g is not None and g[0] == dport:  # an airframe's genuine frame
                        g[1].note_genuine(data)
                        res["captured"] += 1
                for _ in range(GROUND_BURST_DATAGRAMS):
                    i = sent % n
                    f = fuzzers[i]
                    before = f.frames
                    dest = ("127.0.0.1", base + i)
                    if spoof is not None and f.datagrams & 1:
                        airframe = ("127.0.0.1", base + ports.BASE_LOCAL_OFFSET + i)
                        spoof.sendto(f.datagram(), airframe, dest)
                        res["spoofed"] += 1
                    else:
                        _send(attackers[(f.datagrams >> 1) & 1], f.datagram(), dest)
                    sent += f.frames - before
        finally:
            res["wall_s"] = time.perf_counter() - t0
            res["frames"] = sent
            for s in attackers:
                s.close()
            for closable in (spoof, sniff):
                if closable is not None:
                    closable.close()
    res["rc"] = la.wait()
    la.report()
    return res


def _link_counts(out: Path, key: str) -> dict[str, int]:
    """Per aircraft ``link_statistics[id][key]`` of a run's summary (empty if none)."""
    try:
        s = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        return {}
    link = s.get("link_statistics") or {}
    return {k: int(v.get(key, 0)) for k, v in link.items() if isinstance(v, dict)}


def _failure(out: Path) -> str:
    """Why a fuzzed run did not end cleanly: the launcher's reason and the ground's last
    log lines."""
    try:
        reason = json.loads((out / "run.json").read_text()).get("reason")
    except (OSError, ValueError):
        reason = "no run.json"
    try:
        tail = (out / "logs" / "ground.out").read_text().strip().splitlines()[-3:]
    except OSError:
        tail = []
    return f"{reason}; " + " | ".join(tail)


def fuzz_ground(frames: int, *, signed: bool = True, seed: int = 0,
                scenario: str = GROUND_SCENARIO, duration_s: float = GROUND_DURATION_S) -> dict:
    """Fuzz the ground agents of live lockstep runs with ``frames`` frames (module
    docstring); returns the report."""
    from ground.scenario.loader import load_scenario

    n = load_scenario(scenario).n_aircraft
    key = os.urandom(32) if signed else None
    with tempfile.TemporaryDirectory(prefix="quadswarm-fuzz-ground-") as tmp:
        d = Path(tmp)
        kf = _key_file(d, key) if signed else None
        if _ground_run(scenario, n, d / "clean", kf, duration_s, None, 0)["rc"] != 0:
            raise RuntimeError("the clean ground run failed")
        clean_log = (d / "clean" / "log.csv").read_bytes()
        fuzzers = [FrameFuzzer("ground", genuine_sysid=ports.system_id(i),
                               genuine_compid=ports.AUTOPILOT_COMPONENT_ID,
                               target_sysid=ports.GROUND_SYSTEM_ID, key=key, seed=seed + i)
                   for i in range(n)]
        sent = runs = crashes = differing = refused = wrong_address = spoofed = captured = 0
        failures: list[str] = []
        wall = 0.0
        while sent < frames and runs < MAX_GROUND_RUNS:
            out = d / f"fuzzed-{runs}"
            r = _ground_run(scenario, n, out, kf, duration_s, fuzzers, frames - sent)
            runs += 1
            sent += r["frames"]
            spoofed += r["spoofed"]
            captured += r["captured"]
            wall += r["wall_s"]
            crashes += r["rc"] != 0
            if r["rc"] != 0:
                failures.append(_failure(out))
            log = out / "log.csv"
            differing += not (log.exists() and log.read_bytes() == clean_log)
            refused += sum(_link_counts(out, "mavlink_bad_dropped").values())
            wrong_address += sum(_link_counts(out, "wrong_address_dropped").values())
        kinds: dict[str, int] = {}
        for f in fuzzers:
            for kind, c in f.counts.items():
                kinds[kind] = kinds.get(kind, 0) + c
        return {
            "target": "ground", "signed": signed, "scenario": scenario,
            "duration_s": duration_s, "frames_sent": sent,
            "datagrams_sent": sum(f.datagrams for f in fuzzers), "wall_s": round(wall, 3),
            "frames_per_s": round(sent / wall) if wall else 0, "runs": runs,
            "spoofed_datagrams": spoofed, "genuine_frames_captured": captured,
            "crashes": crashes, "failures": failures,
            # a forgery the ground took shows in its log (no count of what it took is kept)
            "accepted_forgeries": differing if signed else None,
            "state_unchanged": differing == 0 and crashes == 0, "runs_differing": differing,
            "refused_by_ground": refused, "dropped_wrong_address": wrong_address,
            "kinds": dict(kinds_table(kinds)),
        }


def fuzz(frames: int, *, target: str = "both", signed: bool = True, seed: int = 0) -> dict:
    """The fuzz report of ``target`` (airframe, ground or both: frames split evenly)."""
    targets = ["airframe", "ground"] if target == "both" else [target]
    share = frames // len(targets)
    rows = []
    for i, t in enumerate(targets):
        n = frames - share * (len(targets) - 1) if i == 0 else share
        rows.append(fuzz_airframe(n, signed=signed, seed=seed) if t == "airframe"
                    else fuzz_ground(n, signed=signed, seed=seed))
    ok = all(r["crashes"] == 0 and not r["accepted_forgeries"] and r["state_unchanged"]
             for r in rows)
    return {"frames_requested": frames, "signed": signed, "seed": seed, "targets": rows,
            "frames_sent": sum(r["frames_sent"] for r in rows), "passed": ok}


def format_table(report: dict) -> str:
    """The report as a plain-text table."""
    head = ("target", "frames", "frames/s", "wall s", "crashes", "forgeries", "unchanged")
    lines = ["  ".join(f"{h:>10}" for h in head)]
    for r in report["targets"]:
        f = r["accepted_forgeries"]
        vals = (r["target"], r["frames_sent"], r["frames_per_s"], r["wall_s"], r["crashes"],
                "n/a" if f is None else f, "yes" if r["state_unchanged"] else "NO")
        lines.append("  ".join(f"{v!s:>10}" for v in vals))
    lines.append(f"signed={report['signed']} seed={report['seed']} "
                 f"passed={'yes' if report['passed'] else 'NO'}")
    return "\n".join(lines)


def add_fuzz_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``quadswarm fuzz``."""
    from ground.cli import positive_int

    p.add_argument("--frames", type=positive_int, default=1_000_000,
                   help="frames in all (split evenly between the targets)")
    p.add_argument("--target", choices=["airframe", "ground", "both"], default="both")
    p.add_argument("--signing", choices=["on", "off"], default="on",
                   help="sign the genuine links (off: only frames refusable by content)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None, help="also write the report as JSON")


def main_fuzz(args: argparse.Namespace) -> int:
    """``quadswarm fuzz``: the table on stdout; exit 1 unless every target passed."""
    report = fuzz(args.frames, target=args.target, signed=args.signing == "on", seed=args.seed)
    print(format_table(report))
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0 if report["passed"] else 1
