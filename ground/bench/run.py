"""``quadswarm bench run``: the distributed swarm's speed, all processes, real MAVLink and
Zenoh, and the full-length check that it equals the in-process run.

Reported per case: simulated seconds per wall second of the lockstep loop (start-up and
shut-down excluded; they are reported separately), the command latency (telemetry arrival
-> command sent, which in lockstep is the critical path of a step), and the CPU seconds of
the ground process and of all airframe processes together, and the ground's step by phase
(``ground.service.profile``: where the time goes).
"""

from __future__ import annotations

import json
import math
import resource
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from ground.bench.bound import compiled_bound, physics_cost, signing_cost
from ground.bench.chain import null_chain
from ground.bench.steal import cpu_times, steal_percent
from ground.ops.launcher import DEFAULT_SPIN_US, Launcher, airframes_per_process
from ground.output.log import Log, read_log
from ground.scenario.loader import load_scenario
from ground.service.profile import PHASES
from ground.sim.fixed_step import run_fixed_step
from sitl.pytest_plugin import free_base_port


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


class _RssSampler:
    """The resident memory of every process a launcher started, summed, sampled every
    ``period_s`` from /proc (the peak of the sums is the run's memory in all)."""

    def __init__(self, la: Launcher, period_s: float = 0.25) -> None:
        self.la = la
        self.period_s = period_s
        self.peak_kb = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.stop.wait(self.period_s):
            total = 0
            for p in list(self.la.children.values()):
                try:
                    with open(f"/proc/{p.pid}/status") as f:
                        for line in f:
                            if line.startswith("VmRSS:"):
                                total += int(line.split()[1])
                                break
                except OSError:
                    continue
            self.peak_kb = max(self.peak_kb, total)

    def __enter__(self) -> _RssSampler:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join()


def run_case(scenario: str, duration: float | None, out: Path,
             spin_us: float = DEFAULT_SPIN_US, per_process: int | str = 1) -> dict:
    s = load_scenario(scenario)
    k = airframes_per_process(per_process, s.n_aircraft)
    cpu0 = _children_cpu()
    ticks0 = cpu_times()
    t0 = time.perf_counter()
    t0_unix = time.time()
    # free ports: another run on the machine may hold the default ones
    la = Launcher(scenario, s.n_aircraft, out, duration=duration, quiet=True, spin_us=spin_us,
                  airframes_per_process=k, timeout_s=3600,
                  base_port=free_base_port(s.n_aircraft))
    with _RssSampler(la) as rss:
        la.start()
        rc = la.wait()
    rep = la.report()
    wall = time.perf_counter() - t0
    cpu = _children_cpu() - cpu0
    steal = steal_percent(ticks0, cpu_times())
    if rc:
        raise RuntimeError(f"{scenario}: {rep['reason']}")
    summ = json.loads((out / "summary.json").read_text())
    sim = summ["duration_s"]
    n_proc = -(-s.n_aircraft // k)
    return {
        "case": f"{scenario}, lockstep, N={s.n_aircraft}, K={k}" + (
            "" if spin_us else ", no spin"),
        "n_aircraft": s.n_aircraft, "spin_us": spin_us, "airframes_per_process": k,
        "airframe_processes": n_proc,
        "sim_s": sim, "loop_wall_s": summ["loop_wall_s"], "total_wall_s": wall,
        "sim_s_per_wall_s": sim / summ["loop_wall_s"],
        "startup_to_first_step_s": summ["loop_start_unix_s"] - t0_unix,
        "peak_rss_all_processes_mb": rss.peak_kb / 1024,
        "ground_peak_rss_mb": summ["peak_rss_flight_kb"] / 1024,
        "rss_per_vehicle_mb": (rss.peak_kb - summ["peak_rss_flight_kb"]) / 1024
        / s.n_aircraft,
        "collision": summ["collision"], "min_separation_m": summ["min_separation_m"],
        "latency_median_us": summ["command_latency_us"]["median"],
        "latency_p99_us": summ["command_latency_us"]["p99"],
        "ground_cpu_s": summ["ground_cpu_s"], "airframes_cpu_s": cpu - summ["ground_cpu_s"],
        "zenoh_samples_per_step": summ["zenoh_samples_sent"] / max(1, round(sim * 250)),
        "ground_step_profile_us": summ.get("step_profile_us", {}),
        "cpu_steal_percent": steal,
    }


def max_difference_to_in_process(out: Path, scenario: str) -> float:
    d = read_log(out / "log.csv")
    r = run_fixed_step(load_scenario(scenario), duration_s=float(d.t[-1]), progress=False)
    ref = Log(r.columns, r.rows, d.n_aircraft)
    return float(np.max(np.linalg.norm(ref.positions() - d.positions(), axis=-1)))


_SLEEPER = """
import select, socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
print(s.getsockname()[1], flush=True)
p = select.poll()
p.register(s.fileno(), select.POLLIN)
while True:
    p.poll()
    try:
        while True:
            if s.recv(2048, socket.MSG_DONTWAIT) == b"q":
                sys.exit(0)
    except BlockingIOError:
        pass
"""


def wakeup_cost(n: int = 5000) -> dict:
    """What one datagram costs its sender when the receiving process sleeps in poll() (it
    must be woken: in lockstep every command and every telemetry message does that) and
    when it is already awake (back-to-back datagrams), in microseconds (median)."""
    import socket
    import subprocess
    import sys

    child = subprocess.Popen([sys.executable, "-c", _SLEEPER], stdout=subprocess.PIPE,
                             text=True)
    try:
        port = int(child.stdout.readline())
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        buf = bytes(60)
        asleep, awake = [], []
        for _ in range(n):
            t0 = time.perf_counter()
            s.sendto(buf, ("127.0.0.1", port))
            asleep.append(time.perf_counter() - t0)
            t1 = time.perf_counter()
            s.sendto(buf, ("127.0.0.1", port))
            awake.append(time.perf_counter() - t1)
            end = time.perf_counter() + 300e-6  # let it fall asleep again
            while time.perf_counter() < end:
                pass
        s.sendto(b"q", ("127.0.0.1", port))
        s.close()
    finally:
        try:
            child.wait(5)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()
    return {"send_to_sleeping_process_us": float(np.median(asleep) * 1e6),
            "send_to_awake_process_us": float(np.median(awake) * 1e6)}


def bench_run(quick: bool = False) -> dict:
    """Every figure of docs/performance.md's distributed table in one run (issue 14's
    acceptance: paper N = 6, sphere-24, sphere-100 over 20 s with its memory, start-up and
    the difference to the in-process run)."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        paper_dur = 10.0 if quick else None
        sphere_dur = 3.0 if quick else 20.0
        out = Path(tmp) / "paper"
        row = run_case("paper", paper_dur, out)
        row["max_position_difference_to_in_process_m"] = max_difference_to_in_process(
            out, "paper")
        rows.append(row)
        # the same run with every process blocking for its datagrams (--spin-us 0)
        rows.append(run_case("paper", paper_dur, Path(tmp) / "paper-block", spin_us=0.0))
        rows.append(run_case("paper", paper_dur, Path(tmp) / "paper-k3", per_process=3))
        rows.append(run_case("paper", paper_dur, Path(tmp) / "paper-auto", per_process="auto"))
        for n in (12, 24):
            rows.append(run_case(f"sphere-{n}", sphere_dur, Path(tmp) / f"s{n}",
                                 per_process="auto"))
        out = Path(tmp) / "s100"
        row = run_case("sphere-100", sphere_dur, out, per_process="auto")
        row["max_position_difference_to_in_process_m"] = max_difference_to_in_process(
            out, "sphere-100")
        rows.append(row)
    print(f"{'case':<44} {'sim s':>6} {'loop s':>7} {'sim/wall':>8} {'lat med':>8} "
          f"{'lat p99':>8} {'ground cpu':>10} {'airframes cpu':>13} {'zenoh/step':>10} "
          f"{'steal %':>7}")
    for r in rows:
        print(f"{r['case']:<44} {r['sim_s']:>6.1f} {r['loop_wall_s']:>7.1f} "
              f"{r['sim_s_per_wall_s']:>8.2f} {r['latency_median_us']:>7.0f}u "
              f"{r['latency_p99_us']:>7.0f}u {r['ground_cpu_s']:>10.1f} "
              f"{r['airframes_cpu_s']:>13.1f} {r['zenoh_samples_per_step']:>10.1f} "
              f"{r['cpu_steal_percent']:>7.1f}")
    print("steal %: CPU time the hypervisor gave to other guests during the case (a shared "
          "VM's noise; compare ratios of cases with little of it)")
    print(f"\n{'case':<44} {'start-up s':>10} {'peak RSS MB':>11} {'ground MB':>9} "
          f"{'MB/vehicle':>10} {'processes':>9} {'min sep m':>9} {'collision':>9}")
    for r in rows:
        print(f"{r['case']:<44} {r['startup_to_first_step_s']:>10.1f} "
              f"{r['peak_rss_all_processes_mb']:>11.0f} {r['ground_peak_rss_mb']:>9.0f} "
              f"{r['rss_per_vehicle_mb']:>10.1f} {r['airframe_processes'] + 1:>9d} "
              f"{r['min_separation_m']:>9.3f} {str(r['collision']):>9}")
    for r in rows:
        if "max_position_difference_to_in_process_m" in r:
            print(f"{r['case']}: max position difference to the in-process fixed-step run "
                  f"over {r['sim_s']:.0f} s: {r['max_position_difference_to_in_process_m']:.3g}"
                  f" m")
    wake = wakeup_cost(500 if quick else 5000)
    print(f"one UDP datagram on loopback costs its sender "
          f"{wake['send_to_sleeping_process_us']:.1f} us when the receiver sleeps in poll(), "
          f"{wake['send_to_awake_process_us']:.1f} us when it is awake (median); a lockstep "
          f"step wakes every airframe process and the ground")
    floor = chain_floor(rows, quick)
    bounds = compiled_bounds(rows, floor, quick)
    for r in rows:
        steps = r["sim_s"] * 250.0
        r["ground_cpu_ms_per_step"] = 1e3 * r["ground_cpu_s"] / steps
        r["airframes_cpu_ms_per_step"] = 1e3 * r["airframes_cpu_s"] / steps
        print(f"{r['case']}: CPU per control step (start-up included; spinning counts): "
              f"ground {r['ground_cpu_ms_per_step']:.2f} ms, airframes "
              f"{r['airframes_cpu_ms_per_step']:.2f} ms; wall {1e3 * r['loop_wall_s'] / steps:.2f}"
              f" ms")
    print("\nwhere the ground's step goes (wall us per step, ground.service.profile; "
          "waiting: the airframes, the network and the other processes):")
    names = [*PHASES, "waiting"]
    print(f"{'case':<44} " + " ".join(f"{k:>9}" for k in names))
    for r in rows:
        p = r["ground_step_profile_us"]
        print(f"{r['case']:<44} " + " ".join(f"{p.get(k, math.nan):>9.1f}" for k in names))
    return {"rows": rows, "wakeup": wake, "null_chain": floor, "compiled_bound": bounds}


def compiled_bounds(rows: list[dict], floors: list[dict], quick: bool = False) -> dict:
    """The compiled bound of every case (``ground.bench.bound``), printed with its parts."""
    sig = signing_cost(2000 if quick else 20000)
    print(f"\nthe compiled bound: the floor plus what no Python is in (ground.bench.bound; "
          f"a signature's SHA-256: ODOMETRY {sig['odometry_us']:.2f} us, HIL_ACTUATOR_CONTROLS "
          f"{sig['controls_us']:.2f} us), us per step:")
    print(f"{'case':<44} {'floor':>7} {'kernels':>7} {'puts':>7} {'signing':>7} "
          f"{'physics':>7} {'bound':>7} {'bound x':>7} {'step':>7} {'x':>6} {'Python':>6}")
    physics: dict[tuple[str, int], float] = {}
    out = []
    for r, f in zip(rows, floors, strict=True):
        key = (r["case"].split(",")[0], r["airframes_per_process"])
        if key not in physics:
            physics[key] = physics_cost(load_scenario(key[0]), key[1], 200 if quick else 2000)
        b = compiled_bound(r, f["mean_us"], sig, physics[key])
        b["case"] = r["case"]
        out.append(b)
        print(f"{r['case']:<44} {b['floor_us']:>7.0f} {b['kernels_us']:>7.0f} "
              f"{b['derivative_puts_us']:>7.0f} {b['signing_us']:>7.0f} {b['physics_us']:>7.0f} "
              f"{b['bound_us']:>7.0f} {b['bound_real_time_factor']:>7.1f} {b['step_us']:>7.0f} "
              f"{r['sim_s_per_wall_s']:>6.2f} {100 * b['python_share']:>5.0f}%")
    print("Python: the share of the case's step that is none of those parts")
    return {"signing": sig, "cases": out}


def chain_floor(rows: list[dict], quick: bool = False) -> list[dict]:
    """The null chain (``ground.bench.chain``) of every case's shape (aircraft, airframes
    per process, spinning or blocking), printed next to the case's own step."""
    print("\nthe floor: the same datagrams per step between as many Python processes, with "
          "no work (ground.bench.chain), against the case's step:")
    print(f"{'case':<44} {'floor us':>8} {'floor x':>8} {'step us':>8} {'x':>6}")
    out = []
    for r in rows:
        n, k = r["n_aircraft"], r["airframes_per_process"]
        f = null_chain(n, k, steps=300 if quick else (500 if n > 50 else 2000),
                       spin=r["spin_us"] > 0)
        step_us = 1e6 * r["loop_wall_s"] / (r["sim_s"] * 250.0)
        f["case"] = r["case"]
        out.append(f)
        print(f"{r['case']:<44} {f['mean_us']:>8.0f} {f['real_time_factor_at_250_hz']:>8.1f} "
              f"{step_us:>8.0f} {r['sim_s_per_wall_s']:>6.2f}")
    return out
