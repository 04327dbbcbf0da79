"""The scenario file format and its TOML loader (:func:`load_scenario`).

A scenario file is TOML. Every key is listed below with its unit; unknown keys are errors
(so typos are caught), and every error is a ``ScenarioError`` with the message
``"<file>: <key>: <reason>"``. Keys of arrays of tables are written ``aircraft[3].offset_m``
(1-based, like the paper's aircraft numbers).

``[scenario]``
    ``name`` (str, default: file stem), ``description`` (str, optional),
    ``duration_s`` (s, required), ``g_m_s2`` (m/s^2, default 9.81),
    ``controller`` ("exact" | "flyable", default "exact").
``[simulation]`` (all optional)
    ``physics_rate_hz`` (Hz, default 1000), ``control_rate_hz`` (Hz, default 250; must divide
    the physics rate), ``output_rate_hz`` (Hz, default 50), ``exact_method`` (an
    explicit ``scipy.integrate.solve_ivp`` method: "RK45" | "RK23" | "DOP853", default
    "RK45"; the implicit ones are refused), ``exact_rtol`` (default 1e-7),
    ``exact_atol`` (default 1e-9).
``[airframe]`` defaults for every aircraft; ``[aircraft.airframe]`` under one
``[[aircraft]]`` overrides any of them for that aircraft.
    ``mass_kg`` (kg), ``inertia_kg_m2`` (kg m^2; 3 numbers = diagonal, or a 3x3 list),
    ``arm_length_m`` (m, L of (3)), ``yaw_coefficient_m`` (m, E_a of (3)),
    ``rotor_thrust_max_n`` (N, default 4.0), ``rotor_thrust_min_n`` (N, default 0.0),
    ``model`` ("ideal" = signed unbounded rotors | "realistic" = rotors clamped to
    [min, max], default "ideal"), ``motor_time_constant_s`` (s, default 0.0).
``[gains]``
    ``K``, ``C1``, ``Gamma`` (3 numbers, or one number = that times I), ``c2``, ``d``, ``a``,
    ``b`` (numbers), ``rho`` (m/s^2, the varrho of (9)/(40); optional, default
    g - sup |zddot_od| over [0, duration]).
``[reference]``
    ``yaw`` (inline table, default constant 0): ``{type="constant", value_rad|value_deg}``,
    ``{type="linear", value_rad|value_deg, rate_rad_s|rate_deg_s}``,
    ``{type="sinusoid", amplitude_rad|amplitude_deg, frequency_hz, phase_rad|phase_deg,
    offset_rad|offset_deg}``.
``[reference.centre]`` the virtual-structure centre eta_od(t) (Remark 2.1.2), one of
    ``type="hold"``: ``position_m`` (m);
    ``type="line"``: ``start_m`` (m), ``velocity_m_s`` (m/s), ``t0_s`` (s), ``ramp_s`` (s);
    ``type="helix"``: ``centre_m`` (m), ``radius_m`` (m), ``angular_rate_rad_s`` (rad/s),
    ``phase_rad`` | ``phase_deg``, ``climb_rate_m_s`` (m/s), ``t0_s`` (s), ``ramp_s`` (s);
    ``type="waypoints"``: ``points_m`` (list of [x, y, z], m), ``times_s`` (s);
    ``type="piecewise"``: ``[[reference.centre.pieces]]``, each with ``start_s`` (s) and
    one of the types above with its keys. Inside a piecewise, ``t0_s`` defaults to the
    piece's ``start_s``; otherwise to 0. ``ramp_s`` defaults to 0 (no C^4 start).
``[[aircraft]]`` one table per aircraft, in order 1..N
    ``position_m`` (m, required), ``velocity_m_s`` (m/s, default 0), attitude as
    ``euler_deg`` or ``euler_rad`` ([roll, pitch, yaw], (4)) or ``quaternion`` ([q0..q3],
    scalar first), default level; ``body_rate_rad_s`` (rad/s, default 0), ``offset_m``
    (m, required: l_i of Remark 2.1.2, eta_id = eta_od + l_i), ``airframe`` (table of
    overrides, optional).

The result is a :class:`ground.scenario.model.Scenario`, checked by
:func:`ground.scenario.checks.check_scenario`.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from ground.control.params import CONTROLLERS
from ground.scenario.checks import check_scenario, exact_method_problem
from ground.scenario.generated import generate_sphere_scenario
from ground.scenario.model import (
    QUAT_TOL,
    REPO_ROOT,
    Gains,
    InitialState,
    Scenario,
    ScenarioError,
    read_only,
)
from ground.scenario.references import SwarmReference
from ground.scenario.table import REQUIRED, Table
from ground.scenario.trajectories import (
    Helix,
    Hold,
    Line,
    Piecewise,
    Trajectory,
    Waypoints,
    sup_vertical_acceleration,
)
from ground.scenario.yaw import ConstantYaw, LinearYaw, SinusoidYaw, YawTrajectory
from sitl.model.airframe import ROTOR_MODELS, AirframeParams
from sitl.model.quaternion import euler_from_quat, quat_from_euler


def _parse_yaw(t: Table) -> YawTrajectory:
    kind = t.string("type", "constant", ("constant", "linear", "sinusoid"))
    if kind == "constant":
        y: YawTrajectory = ConstantYaw(t.angle("value", 0.0))
    elif kind == "linear":
        y = LinearYaw(t.angle("value", 0.0), _rate(t))
    else:
        y = SinusoidYaw(
            t.angle("amplitude"),
            t.number("frequency_hz"),
            t.angle("phase", 0.0),
            t.angle("offset", 0.0),
        )
    t.finish()
    return y


def _rate(t: Table) -> float:
    kr, kd = "rate_rad_s", "rate_deg_s"
    if kr in t.data and kd in t.data:
        raise t.err(kd, f"give only one of {kr} and {kd}")
    if kd in t.data:
        return math.radians(t.number(kd))
    return t.number(kr)


_PIECE_TYPES = ("hold", "line", "helix", "waypoints")


def _parse_piece(t: Table, kind: str, t0_default: float) -> Trajectory:
    try:
        if kind == "hold":
            return Hold(t.vector("position_m"))
        if kind == "line":
            return Line(
                t.vector("start_m"),
                t.vector("velocity_m_s"),
                t.number("t0_s", t0_default),
                t.number("ramp_s", 0.0),
            )
        if kind == "helix":
            return Helix(
                t.vector("centre_m"),
                t.number("radius_m"),
                t.number("angular_rate_rad_s"),
                t.angle("phase", 0.0),
                t.number("climb_rate_m_s", 0.0),
                t.number("t0_s", t0_default),
                t.number("ramp_s", 0.0),
            )
        # waypoints
        pts = t.raw("points_m")
        if not isinstance(pts, list) or not pts:
            raise t.err("points_m", f"expected a list of [x, y, z], got {pts!r}")
        points = np.array([t._vec("points_m", p, 3) for p in pts])
        times = t.raw("times_s")
        if not isinstance(times, list) or len(times) != len(pts):
            raise t.err("times_s", f"expected a list of {len(pts)} numbers, got {times!r}")
        return Waypoints(points, t._vec("times_s", times, len(pts)))
    except ValueError as exc:
        if isinstance(exc, ScenarioError):
            raise
        raise ScenarioError(t.file, t.prefix, str(exc)) from None


def _parse_centre(t: Table) -> Piecewise | Trajectory:
    kind = t.string("type", REQUIRED, ("piecewise", *_PIECE_TYPES))
    if kind != "piecewise":
        c = _parse_piece(t, kind, 0.0)
        t.finish()
        return c
    pieces_raw = t.raw("pieces")
    if not isinstance(pieces_raw, list) or not pieces_raw:
        raise t.err("pieces", "expected a non-empty array of tables [[...pieces]]")
    pieces: list[tuple[float, Trajectory]] = []
    for i, pr in enumerate(pieces_raw):
        pt = Table(pr, f"{t.prefix}.pieces[{i + 1}]", t.file)
        start = pt.number("start_s")
        if pieces and start <= pieces[-1][0]:
            raise pt.err("start_s", f"must be > previous piece's start {pieces[-1][0]}")
        pkind = pt.string("type", REQUIRED, _PIECE_TYPES)
        pieces.append((start, _parse_piece(pt, pkind, start)))
        pt.finish()
    t.finish()
    return Piecewise(pieces)


_AIRFRAME_KEYS = (
    "mass_kg",
    "inertia_kg_m2",
    "arm_length_m",
    "yaw_coefficient_m",
    "rotor_thrust_max_n",
    "rotor_thrust_min_n",
    "model",
    "motor_time_constant_s",
)


def _parse_airframe(defaults: dict, override: Table, file: str | None) -> AirframeParams:
    for k in override.data:
        if k not in _AIRFRAME_KEYS:
            raise override.err(k, "unknown key")
    # Report errors under the table the value came from.
    def tab(k: str) -> Table:
        return override if k in override.data else Table(defaults, "airframe", file)

    mass = tab("mass_kg").number("mass_kg")
    inertia = tab("inertia_kg_m2").matrix3("inertia_kg_m2")
    arm = tab("arm_length_m").number("arm_length_m")
    yaw = tab("yaw_coefficient_m").number("yaw_coefficient_m")
    tmax = tab("rotor_thrust_max_n").number("rotor_thrust_max_n", 4.0)
    tmin = tab("rotor_thrust_min_n").number("rotor_thrust_min_n", 0.0)
    model = tab("model").string("model", "ideal", ROTOR_MODELS)
    tau = tab("motor_time_constant_s").number("motor_time_constant_s", 0.0)
    override.used.update(override.data)
    return AirframeParams(mass, read_only(inertia), arm, yaw, tmax, tmin, model, tau)


def _parse_aircraft(t: Table, defaults: dict) -> tuple[InitialState, np.ndarray, AirframeParams]:
    pos = t.vector("position_m")
    vel = t.vector("velocity_m_s", default=[0.0, 0.0, 0.0])
    rate = t.vector("body_rate_rad_s", default=[0.0, 0.0, 0.0])
    offset = t.vector("offset_m")
    given = [k for k in ("euler_deg", "euler_rad", "quaternion") if t.has(k)]
    if len(given) > 1:
        raise t.err(given[1], f"give only one of {', '.join(given)}")
    if not given:
        euler = np.zeros(3)
        quat = np.array([1.0, 0.0, 0.0, 0.0])
    elif given[0] == "quaternion":
        quat = t.vector("quaternion", 4)
        nq = float(np.linalg.norm(quat))
        if abs(nq - 1.0) > QUAT_TOL:
            raise t.err("quaternion", f"must be a unit quaternion, got norm {nq!r}")
        quat = quat / nq
        euler = np.asarray(euler_from_quat(quat), dtype=float)
    else:
        euler = t.vector(given[0])
        if given[0] == "euler_deg":
            euler = np.radians(euler)
        quat = np.asarray(quat_from_euler(euler[0], euler[1], euler[2]), dtype=float)
    af_tab = t.sub("airframe")
    airframe = _parse_airframe(defaults, af_tab, t.file)
    t.finish()
    init = InitialState(read_only(pos), read_only(vel), read_only(quat), read_only(rate),
                        read_only(euler))
    return init, offset, airframe


def scenario_from_dict(data: dict, source: Path | None = None, *, check: bool = True) -> Scenario:
    """Build (and by default ``check_scenario``) a scenario from a parsed TOML dict."""
    file = str(source) if source is not None else None
    root = Table(data, "", file)

    sc = root.sub("scenario", default_empty=False)
    name = sc.string("name", Path(source).stem if source is not None else "scenario")
    description = sc.string("description", "")
    duration = sc.number("duration_s")
    g = sc.number("g_m_s2", 9.81)
    controller = sc.string("controller", "exact", CONTROLLERS)
    sc.finish()

    sim = root.sub("simulation")
    physics = sim.number("physics_rate_hz", 1000.0)
    control = sim.number("control_rate_hz", 250.0)
    output = sim.number("output_rate_hz", 50.0)
    method = sim.string("exact_method", "RK45")
    method_problem = exact_method_problem(method)
    if method_problem:
        raise sim.err("exact_method", method_problem)
    rtol = sim.number("exact_rtol", 1e-7)
    atol = sim.number("exact_atol", 1e-9)
    sim.finish()

    af_defaults = root.sub("airframe")
    for k in af_defaults.data:
        if k not in _AIRFRAME_KEYS:
            raise af_defaults.err(k, "unknown key")
        af_defaults.used.add(k)

    ref = root.sub("reference", default_empty=False)
    yaw = _parse_yaw(ref.sub("yaw"))
    centre = _parse_centre(ref.sub("centre", default_empty=False))
    ref.finish()

    ac_raw = root.raw("aircraft")
    if not isinstance(ac_raw, list) or not ac_raw:
        raise root.err("aircraft", "expected a non-empty array of tables [[aircraft]]")
    inits, offsets, airframes = [], [], []
    for i, a in enumerate(ac_raw):
        init, off, af = _parse_aircraft(Table(a, f"aircraft[{i + 1}]", file), af_defaults.data)
        inits.append(init)
        offsets.append(off)
        airframes.append(af)
    reference = SwarmReference(centre, np.array(offsets), yaw)

    gt = root.sub("gains", default_empty=False)
    K = gt.vector("K", scalar_ok=True)
    C1 = gt.vector("C1", scalar_ok=True)
    c2 = gt.number("c2")
    Gamma = gt.vector("Gamma", scalar_ok=True)
    d = gt.number("d")
    a = gt.number("a")
    b = gt.number("b")
    if gt.has("rho"):
        rho = gt.number("rho")
    else:
        rho = g - sup_vertical_acceleration(centre, 0.0, max(duration, 0.0))[0]
    gt.finish()
    gains = Gains(read_only(K), read_only(C1), c2, read_only(Gamma), d, a, b, rho)

    root.finish()
    s = Scenario(
        name=name,
        source=Path(source) if source is not None else None,
        g=g,
        duration_s=duration,
        airframes=tuple(airframes),
        initial=tuple(inits),
        reference=reference,
        gains=gains,
        controller=controller,
        physics_rate_hz=physics,
        control_rate_hz=control,
        output_rate_hz=output,
        exact_method=method,
        exact_rtol=rtol,
        exact_atol=atol,
        description=description,
    )
    if check:
        check_scenario(s)
    return s


def _resolve(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if isinstance(name_or_path, Path) or p.suffix == ".toml" or len(p.parts) > 1:
        return p
    for base in (Path.cwd() / "scenarios", REPO_ROOT / "scenarios"):
        cand = base / f"{p.name}.toml"
        if cand.is_file():
            return cand
    return REPO_ROOT / "scenarios" / f"{p.name}.toml"


def load_scenario(name_or_path: str | Path, *, check: bool = True) -> Scenario:
    """Load and check a scenario: a path to a .toml or a bare name in ``scenarios/``.

    A bare name is looked up in ``./scenarios/`` first, then in the repository's. The bare
    name ``sphere-N`` (no such file) is the generated scenario of
    :func:`generate_sphere_scenario` with N aircraft, so every process of a distributed run
    can name it. ``check=False``: parsed only, without :func:`check_scenario`.
    """
    path = _resolve(name_or_path)
    m = re.fullmatch(r"sphere-(\d+)", str(name_or_path))
    if m and not path.is_file():
        return generate_sphere_scenario(int(m.group(1)))
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ScenarioError(path, "(file)", "no such scenario file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(path, "(file)", f"cannot read: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(path, "(syntax)", f"invalid TOML: {exc}") from None
    return scenario_from_dict(data, path, check=check)


def with_overrides(s: Scenario, **changes: Any) -> Scenario:
    """``dataclasses.replace`` on a scenario (not re-checked; call ``check_scenario``)."""
    return dataclasses.replace(s, **changes)
