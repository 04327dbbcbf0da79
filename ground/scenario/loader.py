"""Scenario description: airframes, initial states, references, gains; TOML loader; checks.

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
    the physics rate), ``output_rate_hz`` (Hz, default 50), ``exact_method`` (a
    ``scipy.integrate.solve_ivp`` method, default "RK45"), ``exact_rtol`` (default 1e-7),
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
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ground.scenario.references import (
    ConstantYaw,
    Helix,
    Hold,
    Line,
    LinearYaw,
    Piecewise,
    SinusoidYaw,
    SwarmReference,
    Trajectory,
    Waypoints,
    YawTrajectory,
    _max_vertical_acceleration,
)
from sitl.model.airframe import ROTOR_MODELS, AirframeParams
from sitl.model.quaternion import euler_from_quat, quat_from_euler

__all__ = [
    "ScenarioError",
    "AirframeParams",
    "Gains",
    "InitialState",
    "Scenario",
    "load_scenario",
    "scenario_from_dict",
    "check_scenario",
    "with_overrides",
    "generate_sphere_scenario",
    "chi_star",
    "CONTROLLERS",
    "MODELS",
    "EXACT_METHODS",
]

CONTROLLERS = ("exact", "flyable")
MODELS = ROTOR_MODELS
EXACT_METHODS = ("RK45", "RK23", "DOP853", "Radau", "BDF", "LSODA")
REPO_ROOT = Path(__file__).resolve().parents[2]
_QUAT_TOL = 1e-6


class ScenarioError(ValueError):
    """A bad scenario: ``"<file>: <key>: <reason>"``."""

    def __init__(self, file: str | Path | None, key: str, reason: str) -> None:
        self.file = str(file) if file is not None else "<scenario>"
        self.key = key
        self.reason = reason
        super().__init__(f"{self.file}: {key}: {reason}")


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Gains:
    """Controller gains of (31)-(32), (38), (58); ``rho`` is the varrho of (9)/(40)."""

    K: np.ndarray
    C1: np.ndarray
    c2: float
    Gamma: np.ndarray
    d: float
    a: float
    b: float
    rho: float


@dataclass(frozen=True, eq=False)
class InitialState:
    """Initial state of one aircraft; ``euler_rad`` as given (continuous-branch seed)."""

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    quaternion: np.ndarray
    body_rate_rad_s: np.ndarray
    euler_rad: np.ndarray


@dataclass(frozen=True, eq=False)
class Scenario:
    """Everything needed to run one simulation."""

    name: str
    source: Path | None
    g: float
    duration_s: float
    airframes: tuple[AirframeParams, ...]
    initial: tuple[InitialState, ...]
    reference: SwarmReference
    gains: Gains
    controller: str = "exact"
    physics_rate_hz: float = 1000.0
    control_rate_hz: float = 250.0
    output_rate_hz: float = 50.0
    exact_method: str = "RK45"
    exact_rtol: float = 1e-7
    exact_atol: float = 1e-9
    description: str = ""

    @property
    def n_aircraft(self) -> int:
        return len(self.initial)


# --------------------------------------------------------------------------------------
# Parsing helpers
# --------------------------------------------------------------------------------------

_REQUIRED = object()


class _Table:
    """Reads typed keys from one TOML table and reports unknown keys."""

    def __init__(self, data: Any, prefix: str, file: str | None) -> None:
        self.file = file
        self.prefix = prefix
        if not isinstance(data, dict):
            raise ScenarioError(file, prefix, f"must be a table, got {type(data).__name__}")
        self.data = data
        self.used: set[str] = set()

    def key(self, k: str) -> str:
        return f"{self.prefix}.{k}" if self.prefix else k

    def err(self, k: str, reason: str) -> ScenarioError:
        return ScenarioError(self.file, self.key(k), reason)

    def has(self, k: str) -> bool:
        return k in self.data

    def raw(self, k: str, default: Any = _REQUIRED) -> Any:
        if k not in self.data:
            if default is _REQUIRED:
                raise self.err(k, "required key is missing")
            return default
        self.used.add(k)
        return self.data[k]

    def number(self, k: str, default: Any = _REQUIRED) -> float:
        v = self.raw(k, default)
        if v is default and k not in self.data:
            return v
        return self._num(k, v)

    def _num(self, k: str, v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.err(k, f"expected a number, got {type(v).__name__} {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise self.err(k, f"must be finite, got {v}")
        return v

    def string(self, k: str, default: Any = _REQUIRED, choices: tuple[str, ...] = ()) -> str:
        v = self.raw(k, default)
        if not isinstance(v, str):
            raise self.err(k, f"expected a string, got {type(v).__name__} {v!r}")
        if choices and v not in choices:
            raise self.err(k, f"must be one of {', '.join(map(repr, choices))}, got {v!r}")
        return v

    def vector(self, k: str, n: int = 3, default: Any = _REQUIRED, scalar_ok: bool = False):
        if k not in self.data and default is not _REQUIRED:
            return None if default is None else np.array(default, dtype=float)
        v = self.raw(k)
        if scalar_ok and isinstance(v, int | float) and not isinstance(v, bool):
            return np.full(n, self._num(k, v))
        return self._vec(k, v, n)

    def _vec(self, k: str, v: Any, n: int) -> np.ndarray:
        if not isinstance(v, list) or len(v) != n:
            raise self.err(k, f"expected a list of {n} numbers, got {v!r}")
        out = np.empty(n)
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, int | float):
                raise self.err(k, f"expected a list of {n} numbers, got {v!r}")
            out[i] = float(x)
        if not np.all(np.isfinite(out)):
            raise self.err(k, f"must be finite, got {v!r}")
        return out

    def matrix3(self, k: str, default: Any = _REQUIRED) -> np.ndarray:
        v = self.raw(k, default)
        if isinstance(v, list) and len(v) == 3 and all(isinstance(r, list) for r in v):
            return np.array([self._vec(k, r, 3) for r in v])
        return np.diag(self._vec(k, v, 3))

    def angle(self, base: str, default: float | None = _REQUIRED) -> float:
        """``<base>_rad`` or ``<base>_deg`` (exactly one), in radians."""
        kr, kd = f"{base}_rad", f"{base}_deg"
        if kr in self.data and kd in self.data:
            raise self.err(kd, f"give only one of {kr} and {kd}")
        if kr in self.data:
            return self.number(kr)
        if kd in self.data:
            return math.radians(self.number(kd))
        if default is _REQUIRED:
            raise self.err(kr, f"required key is missing (or {kd})")
        return default

    def sub(self, k: str, default_empty: bool = True) -> _Table:
        if k not in self.data:
            if not default_empty:
                raise self.err(k, "required table is missing")
            return _Table({}, self.key(k), self.file)
        return _Table(self.raw(k), self.key(k), self.file)

    def finish(self) -> None:
        extra = [k for k in self.data if k not in self.used]
        if extra:
            raise self.err(extra[0], "unknown key")


def _parse_yaw(t: _Table) -> YawTrajectory:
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


def _rate(t: _Table) -> float:
    kr, kd = "rate_rad_s", "rate_deg_s"
    if kr in t.data and kd in t.data:
        raise t.err(kd, f"give only one of {kr} and {kd}")
    if kd in t.data:
        return math.radians(t.number(kd))
    return t.number(kr)


_PIECE_TYPES = ("hold", "line", "helix", "waypoints")


def _parse_piece(t: _Table, kind: str, t0_default: float) -> Trajectory:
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


def _parse_centre(t: _Table) -> Piecewise | Trajectory:
    kind = t.string("type", _REQUIRED, ("piecewise", *_PIECE_TYPES))
    if kind != "piecewise":
        c = _parse_piece(t, kind, 0.0)
        t.finish()
        return c
    pieces_raw = t.raw("pieces")
    if not isinstance(pieces_raw, list) or not pieces_raw:
        raise t.err("pieces", "expected a non-empty array of tables [[...pieces]]")
    pieces: list[tuple[float, Trajectory]] = []
    for i, pr in enumerate(pieces_raw):
        pt = _Table(pr, f"{t.prefix}.pieces[{i + 1}]", t.file)
        start = pt.number("start_s")
        if pieces and start <= pieces[-1][0]:
            raise pt.err("start_s", f"must be > previous piece's start {pieces[-1][0]}")
        pkind = pt.string("type", _REQUIRED, _PIECE_TYPES)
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


def _parse_airframe(defaults: dict, override: _Table, file: str | None) -> AirframeParams:
    for k in override.data:
        if k not in _AIRFRAME_KEYS:
            raise override.err(k, "unknown key")
    # Report errors under the table the value came from.
    def tab(k: str) -> _Table:
        return override if k in override.data else _Table(defaults, "airframe", file)

    mass = tab("mass_kg").number("mass_kg")
    inertia = tab("inertia_kg_m2").matrix3("inertia_kg_m2")
    arm = tab("arm_length_m").number("arm_length_m")
    yaw = tab("yaw_coefficient_m").number("yaw_coefficient_m")
    tmax = tab("rotor_thrust_max_n").number("rotor_thrust_max_n", 4.0)
    tmin = tab("rotor_thrust_min_n").number("rotor_thrust_min_n", 0.0)
    model = tab("model").string("model", "ideal", MODELS)
    tau = tab("motor_time_constant_s").number("motor_time_constant_s", 0.0)
    override.used.update(override.data)
    return AirframeParams(mass, _ro(inertia), arm, yaw, tmax, tmin, model, tau)


def _parse_aircraft(t: _Table, defaults: dict) -> tuple[InitialState, np.ndarray, AirframeParams]:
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
        if abs(nq - 1.0) > _QUAT_TOL:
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
    init = InitialState(_ro(pos), _ro(vel), _ro(quat), _ro(rate), _ro(euler))
    return init, offset, airframe


def scenario_from_dict(data: dict, source: Path | None = None, *, check: bool = True) -> Scenario:
    """Build (and by default ``check_scenario``) a scenario from a parsed TOML dict."""
    file = str(source) if source is not None else None
    root = _Table(data, "", file)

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
    method = sim.string("exact_method", "RK45", EXACT_METHODS)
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
        init, off, af = _parse_aircraft(_Table(a, f"aircraft[{i + 1}]", file), af_defaults.data)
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
        rho = g - _max_vertical_acceleration(centre, 0.0, max(duration, 0.0))[0]
    gt.finish()
    gains = Gains(_ro(K), _ro(C1), c2, _ro(Gamma), d, a, b, rho)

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


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load and check a scenario: a path to a .toml or a bare name in ``scenarios/``.

    A bare name is looked up in ``./scenarios/`` first, then in the repository's. The bare
    name ``sphere-N`` (no such file) is the generated scenario of
    :func:`generate_sphere_scenario` with N aircraft, so every process of a distributed run
    can name it.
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
    return scenario_from_dict(data, path)


def with_overrides(s: Scenario, **changes: Any) -> Scenario:
    """``dataclasses.replace`` on a scenario (not re-checked; call ``check_scenario``)."""
    return dataclasses.replace(s, **changes)


# --------------------------------------------------------------------------------------
# Checks
# --------------------------------------------------------------------------------------


def chi_star(reference: SwarmReference, K: np.ndarray) -> tuple[float, tuple[int, int] | None]:
    """chi* of (29)-(30): min over pairs of l_ij^T K l_ij (constant offsets), and the pair.

    The centre is common, so eta_ijd(t) = l_i - l_j for all t. Returns (inf, None) for one
    aircraft. The pair is 1-based.
    """
    off = reference.offsets_m
    k = np.asarray(K, dtype=float)
    best, pair = math.inf, None
    for i in range(len(off)):
        for j in range(i + 1, len(off)):
            dl = off[i] - off[j]
            v = float(dl @ (k * dl))
            if v < best:
                best, pair = v, (i + 1, j + 1)
    return best, pair


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def check_scenario(s: Scenario) -> None:
    """Check a scenario before running; raise ``ScenarioError`` naming what is violated.

    Checks (32) ``0 < a < b <= chi*``; (9) ``sup |zddot_d| <= g - rho`` with ``rho > 0``;
    (40) ``m_i (rho - k_3 - 2 c_13) > 0`` per aircraft (the paper prints ``k_1``, but the
    bound is on the z channel Phi_3 of (38)-(39), so the z-channel gain k_3 is used);
    (6) ``||eta_ij(0)|| > 0`` and ``chi_ij(0) > a`` for every pair (else the barrier (31) is
    infinite at start); (8) distinct reference offsets; and basic sanity of airframes,
    rates, gains and initial quaternions.
    """
    f = s.source
    E = ScenarioError
    n = s.n_aircraft
    ref = s.reference

    # --- basic sanity --------------------------------------------------------------------
    if not (math.isfinite(s.duration_s) and s.duration_s > 0):
        raise E(f, "scenario.duration_s", f"must be > 0, got {_fmt(s.duration_s)}")
    if not (math.isfinite(s.g) and s.g > 0):
        raise E(f, "scenario.g_m_s2", f"must be > 0, got {_fmt(s.g)}")
    if s.controller not in CONTROLLERS:
        raise E(f, "scenario.controller", f"must be one of {CONTROLLERS}, got {s.controller!r}")
    if s.exact_method not in EXACT_METHODS:
        raise E(f, "simulation.exact_method", f"must be one of {EXACT_METHODS}")
    for key in ("physics_rate_hz", "control_rate_hz", "output_rate_hz", "exact_rtol",
                "exact_atol"):
        v = getattr(s, key)
        if not (math.isfinite(v) and v > 0):
            raise E(f, f"simulation.{key}", f"must be > 0, got {_fmt(v)}")
    ratio = s.physics_rate_hz / s.control_rate_hz
    if ratio < 1 - 1e-12 or abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio):
        raise E(
            f,
            "simulation.control_rate_hz",
            f"physics_rate_hz / control_rate_hz must be an integer >= 1, got "
            f"{_fmt(s.physics_rate_hz)} / {_fmt(s.control_rate_hz)} = {ratio:.6g}",
        )
    if n < 1:
        raise E(f, "aircraft", "need at least one aircraft")
    if len(s.airframes) != n or ref.n_aircraft != n:
        raise E(
            f,
            "aircraft",
            f"{n} initial states but {len(s.airframes)} airframes and "
            f"{ref.n_aircraft} reference offsets",
        )
    for i, af in enumerate(s.airframes, 1):
        k = f"aircraft[{i}].airframe"
        for name in ("mass_kg", "arm_length_m", "yaw_coefficient_m"):
            v = getattr(af, name)
            if not (math.isfinite(v) and v > 0):
                raise E(f, f"{k}.{name}", f"must be > 0, got {_fmt(v)}")
        J = np.asarray(af.inertia_kg_m2, dtype=float)
        if J.shape != (3, 3) or not np.all(np.isfinite(J)):
            raise E(f, f"{k}.inertia_kg_m2", f"must be a finite 3x3 matrix, got {J.tolist()}")
        if not np.allclose(J, J.T, rtol=1e-12, atol=1e-15):
            raise E(f, f"{k}.inertia_kg_m2", f"must be symmetric, got {J.tolist()}")
        lam = float(np.linalg.eigvalsh(J).min())
        if lam <= 0:
            raise E(f, f"{k}.inertia_kg_m2", f"must be positive definite, min eigenvalue {lam:g}")
        if af.model not in MODELS:
            raise E(f, f"{k}.model", f"must be one of {MODELS}, got {af.model!r}")
        if not (math.isfinite(af.rotor_thrust_max_n) and math.isfinite(af.rotor_thrust_min_n)):
            raise E(f, f"{k}.rotor_thrust_max_n", "rotor thrust limits must be finite")
        if not af.rotor_thrust_max_n > af.rotor_thrust_min_n:
            raise E(
                f,
                f"{k}.rotor_thrust_max_n",
                f"requires rotor_thrust_max_n > rotor_thrust_min_n, got "
                f"{_fmt(af.rotor_thrust_max_n)} <= {_fmt(af.rotor_thrust_min_n)}",
            )
        if not (math.isfinite(af.motor_time_constant_s) and af.motor_time_constant_s >= 0):
            raise E(f, f"{k}.motor_time_constant_s",
                    f"must be >= 0, got {_fmt(af.motor_time_constant_s)}")
    for i, x in enumerate(s.initial, 1):
        k = f"aircraft[{i}]"
        for name, shape in (("position_m", (3,)), ("velocity_m_s", (3,)),
                            ("body_rate_rad_s", (3,)), ("quaternion", (4,)),
                            ("euler_rad", (3,))):
            v = np.asarray(getattr(x, name), dtype=float)
            if v.shape != shape or not np.all(np.isfinite(v)):
                raise E(f, f"{k}.{name}", f"must be {shape[0]} finite numbers, got {v.tolist()}")
        nq = float(np.linalg.norm(x.quaternion))
        if abs(nq - 1.0) > _QUAT_TOL:
            raise E(f, f"{k}.quaternion", f"must be a unit quaternion, got norm {nq!r}")
    if not np.all(np.isfinite(ref.offsets_m)):
        raise E(f, "aircraft.offset_m", "reference offsets must be finite")

    # --- gains ---------------------------------------------------------------------------
    gn = s.gains
    for name in ("K", "C1", "Gamma"):
        v = np.asarray(getattr(gn, name), dtype=float)
        if v.shape != (3,) or not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise E(f, f"gains.{name}", f"must be 3 finite positive numbers, got {v.tolist()}")
    for name in ("c2", "d"):
        v = getattr(gn, name)
        if not (math.isfinite(v) and v > 0):
            raise E(f, f"gains.{name}", f"must be > 0, got {_fmt(v)}")
    a, b = gn.a, gn.b
    if not (math.isfinite(a) and math.isfinite(b)):
        raise E(f, "gains.a", f"a and b must be finite, got a={_fmt(a)}, b={_fmt(b)}")

    # --- (8): distinct offsets -----------------------------------------------------------
    off = ref.offsets_m
    for i in range(n):
        for j in range(i + 1, n):
            dist = float(np.linalg.norm(off[i] - off[j]))
            if not dist > 0:
                raise E(
                    f,
                    f"aircraft[{j + 1}].offset_m",
                    f"(8) requires ||eta_id - eta_jd|| > 0 for pair ({i + 1}, {j + 1}), "
                    f"got {_fmt(dist)} (identical offsets {off[i].tolist()})",
                )

    # --- (32) ----------------------------------------------------------------------------
    cs, pair = chi_star(ref, gn.K)
    cs_txt = _fmt(cs) + (f" (pair ({pair[0]}, {pair[1]}))" if pair else "")
    if not (0 < a < b <= cs):
        key = "gains.a" if not (0 < a < b) else "gains.b"
        raise E(
            f,
            key,
            f"(32) requires 0 < a < b <= chi* = {cs_txt}, got a={_fmt(a)}, b={_fmt(b)}",
        )

    # --- (9) -----------------------------------------------------------------------------
    rho = gn.rho
    if not (math.isfinite(rho) and rho > 0):
        raise E(f, "gains.rho", f"(9) requires rho > 0, got rho={_fmt(rho)}")
    zdd, t_at = _max_vertical_acceleration(ref.centre, 0.0, s.duration_s)
    if zdd > s.g - rho + 1e-12:
        raise E(
            f,
            "gains.rho",
            f"(9) requires sup |zddot_d| <= g - rho = {_fmt(s.g - rho)}, got "
            f"|zddot_d| = {_fmt(zdd)} at t = {_fmt(t_at)} s",
        )

    # --- (40) ----------------------------------------------------------------------------
    k3, c13 = float(gn.K[2]), float(gn.C1[2])
    for i, af in enumerate(s.airframes, 1):
        val = af.mass_kg * (rho - k3 - 2.0 * c13)
        if not val > 0:
            raise E(
                f,
                "gains.C1",
                f"(40) requires m_i (rho - k_3 - 2 c_13) > 0 for aircraft {i}, got "
                f"{_fmt(af.mass_kg)} * ({_fmt(rho)} - {_fmt(k3)} - 2*{_fmt(c13)}) = {_fmt(val)}",
            )

    # --- (6): initial separation and chi_ij(0) > a ---------------------------------------
    etadot_d0 = ref.eta_d(0.0)[:, 1, :]
    pos = np.array([x.position_m for x in s.initial])
    ve = np.array([x.velocity_m_s for x in s.initial]) - etadot_d0
    Kv = np.asarray(gn.K, dtype=float)
    for i in range(n):
        for j in range(i + 1, n):
            eij = pos[i] - pos[j]
            dist = float(np.linalg.norm(eij))
            if not dist > 0:
                raise E(
                    f,
                    f"aircraft[{j + 1}].position_m",
                    f"(6) requires ||eta_ij(0)|| > 0 for pair ({i + 1}, {j + 1}), got "
                    f"{_fmt(dist)} (both at {pos[i].tolist()})",
                )
            di = (1.0 + 0.5 * ve[i] ** 2) * ve[i]
            dj = (1.0 + 0.5 * ve[j] ** 2) * ve[j]
            chi = float(eij @ (Kv * eij + di - dj))
            if not chi > a:
                raise E(
                    f,
                    f"aircraft[{j + 1}].position_m",
                    f"(6)/(31) requires chi_ij(0) > a = {_fmt(a)} for pair ({i + 1}, {j + 1}), "
                    f"got chi_{i + 1}{j + 1}(0) = {_fmt(chi)}",
                )


# --------------------------------------------------------------------------------------
# Generated scenarios
# --------------------------------------------------------------------------------------


def _fibonacci_sphere(n: int) -> np.ndarray:
    """n nearly uniform unit vectors (Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = math.pi * (3.0 - math.sqrt(5.0)) * np.arange(n)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def generate_sphere_scenario(n: int, *, base: Scenario | None = None) -> Scenario:
    """n aircraft on a sphere swapping to antipodal references, like Section V.

    Start ``R l_i + [0, 0, 2R]``, reference ``-R l_i + [0, 0, 2R]`` held until 40 s, then the
    paper's helix (radius 25 m, -0.05 rad/s, climb 0.5 m/s; errata item 4) from the centre.
    ``l_i`` are Fibonacci points; R >= 25 m is chosen so that (32) holds with ``base``'s
    gains (b <= min l_ij^T K l_ij, with 10 % margin), which also gives chi_ij(0) > a.
    Attitudes follow the paper's ``[4, -4, 1] pi / (6 i)``. Airframe, gains and rates come
    from ``base`` (default: the ``paper`` scenario).
    """
    if n < 2:
        raise ValueError(f"generate_sphere_scenario needs n >= 2, got {n}")
    if base is None:
        base = load_scenario(REPO_ROOT / "scenarios" / "paper.toml")
    l = _fibonacci_sphere(n)
    d2 = min(float(np.sum((l[i] - l[j]) ** 2)) for i in range(n) for j in range(i + 1, n))
    kmin = float(np.min(base.gains.K))
    R = max(25.0, math.ceil(math.sqrt(1.1 * base.gains.b / (kmin * d2)) * 2.0) / 2.0)
    top = np.array([0.0, 0.0, 2.0 * R])
    radius = 25.0
    centre = Piecewise(
        [
            (0.0, Hold(top)),
            (40.0, Helix(top + [0.0, -radius, 0.0], radius, -0.05, math.pi / 2, 0.5, 40.0)),
        ]
    )
    reference = SwarmReference(centre, -R * l, ConstantYaw(0.0))
    inits = []
    for i in range(1, n + 1):
        e = np.array([4.0, -4.0, 1.0]) * math.pi / (6 * i)
        q = np.asarray(quat_from_euler(e[0], e[1], e[2]), dtype=float)
        z3 = np.zeros(3)
        inits.append(InitialState(_ro(R * l[i - 1] + top), _ro(z3), _ro(q), _ro(z3), _ro(e)))
    af = base.airframes[0]
    s = dataclasses.replace(
        base,
        name=f"sphere-{n}",
        source=None,
        airframes=tuple(af for _ in range(n)),
        initial=tuple(inits),
        reference=reference,
        description=f"{n} aircraft on a sphere of radius {R:g} m swapping to antipodes",
    )
    check_scenario(s)
    return s
