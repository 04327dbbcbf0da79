"""``quadswarm airframe``: a vehicle process configured from a scenario (composition root);
with ``--instances`` several vehicles of the scenario in one process (``sitl.vehicle.host``).

The scenario -> vehicle conversion lives here, on the ground's side of the layers: the
vehicle (``sitl.vehicle``) knows nothing of scenarios, references or controller gains. The
scenario is loaded without the ground's checks (an airframe must start even when the
ground's gains fail theirs); the vehicle checks its own values
(``sitl.vehicle.config.check_config``).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import numpy as np

from sitl.vehicle.cli import add_arguments as add_vehicle_arguments
from sitl.vehicle.cli import config_from_args, run_from_args
from sitl.vehicle.config import AirframeConfig


def add_airframe_arguments(p: argparse.ArgumentParser) -> None:
    """``--scenario`` and ``--aircraft``, then the vehicle's own options."""
    p.add_argument("--scenario", default="landed",
                   help="scenario name or TOML path (default: landed, one vehicle on the ground "
                   "at the origin)")
    p.add_argument("--aircraft", type=int, default=None,
                   help="aircraft of the scenario, 1-based (default I+1)")
    add_vehicle_arguments(p)


def airframe_config_from_scenario(scenario, instance: int,
                                  aircraft: int | None = None) -> AirframeConfig:
    """The vehicle configuration of one aircraft of a scenario: aircraft ``aircraft``
    (1-based) or, by default, ``instance + 1`` (a one-aircraft scenario serves every
    instance). Physical parameters, initial state, rates, label; the rest default."""
    s = scenario
    idx = (aircraft - 1) if aircraft is not None else (0 if s.n_aircraft == 1 else instance)
    if not 0 <= idx < s.n_aircraft:
        raise SystemExit(f"quadswarm airframe: scenario {s.name} has {s.n_aircraft} aircraft; "
                         f"give --aircraft 1..{s.n_aircraft} for instance {instance}")
    af, init = s.airframes[idx], s.initial[idx]
    ideal = af.model == "ideal"
    x0 = np.concatenate([init.position_m, init.velocity_m_s, init.quaternion,
                         init.body_rate_rad_s]).astype(float)
    return AirframeConfig(
        instance=instance,
        mass_kg=af.mass_kg,
        inertia_kg_m2=np.array(af.inertia_kg_m2, dtype=float),
        arm_length_m=af.arm_length_m,
        yaw_coefficient_m=af.yaw_coefficient_m,
        rotor_thrust_max_n=af.rotor_thrust_max_n,
        rotor_thrust_min_n=af.rotor_thrust_min_n,
        reversible=ideal,
        motor_time_constant_s=0.0 if ideal else af.motor_time_constant_s,
        g_m_s2=s.g,
        physics_rate_hz=s.physics_rate_hz,
        control_rate_hz=s.control_rate_hz,
        initial_state=x0,
        label=f"{s.name}[{idx + 1}]",
    )


def airframe_base_config(args: argparse.Namespace) -> AirframeConfig:
    """The base configuration of ``quadswarm airframe``'s ``--scenario`` / ``--aircraft``."""
    from ground.scenario.loader import load_scenario  # only when an airframe starts

    scenario = load_scenario(args.scenario, check=False)
    return airframe_config_from_scenario(scenario, args.instance, args.aircraft)


def airframe_config_from_args(args: argparse.Namespace) -> AirframeConfig:
    """The whole configuration of parsed ``quadswarm airframe`` options."""
    return config_from_args(args, airframe_base_config(args))


def _base_configs() -> Callable[[argparse.Namespace], AirframeConfig]:
    """:func:`airframe_base_config` loading each scenario once (``--instances``: one base
    configuration per hosted vehicle, all from the same scenario)."""
    from ground.scenario.loader import load_scenario

    loaded: dict[str, object] = {}

    def base(args: argparse.Namespace) -> AirframeConfig:
        if args.scenario not in loaded:
            loaded[args.scenario] = load_scenario(args.scenario, check=False)
        return airframe_config_from_scenario(loaded[args.scenario], args.instance,
                                             args.aircraft)
    return base


def main_airframe(args: argparse.Namespace) -> int:
    """Run ``quadswarm airframe`` (``sitl.vehicle.cli.run_from_args``)."""
    return run_from_args(args, _base_configs() if getattr(args, "instances", None)
                         else airframe_base_config)


__all__ = ["add_airframe_arguments", "airframe_base_config", "airframe_config_from_args",
           "airframe_config_from_scenario", "main_airframe"]
