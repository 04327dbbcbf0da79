"""Wire conventions of the airframe processes: ports, hosts, MAVLink ids and their defaults.

PX4 multi-vehicle SITL numbers (instance ``I`` = 0..9, kept exactly)
    offboard / API link: the airframe binds local UDP ``14580 + I`` and sends to remote UDP
    ``14540 + I`` on the ground host (default 127.0.0.1) — MAVSDK ``udpin://0.0.0.0:14540``,
    MAVROS ``udp://:14540@`` and the quadswarm ground agents connect unchanged;
    optional GCS link: local ``18570 + I`` -> remote ``14550`` (QGroundControl's default).

Swarm scheme (instance ``I`` >= 10)
    PX4 caps the offboard remote port at 14549 and shares it above instance 9 (and
    ``14540 + 10`` would hit QGroundControl's 14550), so instances 10 and above use
    remote ``20000 + I`` and local ``25000 + I`` (both bases configurable). The GCS link keeps
    local ``18570 + I`` -> remote 14550. With the default bases the ranges
    14540-14549, 14580-14589, 18570-19569, 20010-20999 and 25010-25999 never overlap each
    other, QGroundControl's 14550 or PX4's simulator ports (4560+I, 14560+I), for instances
    up to :data:`MAX_INSTANCE` = 999; all are below Linux's ephemeral range (32768+).

MAVLink ids
    system id ``I + 1`` (1..254: MAVLink reserves 0 for broadcast and 255 is the GCS
    convention, so the default mapping covers instances 0..253; larger swarms give explicit
    system ids per network), component 1 (``MAV_COMP_ID_AUTOPILOT1``). The ground side uses
    system 255 and component 190 (``MAV_COMP_ID_MISSIONPLANNER``) by default.
"""

from __future__ import annotations

from dataclasses import dataclass

DEFAULT_GROUND_HOST = "127.0.0.1"
DEFAULT_BIND_HOST = "0.0.0.0"

PX4_OFFBOARD_REMOTE_BASE = 14540
PX4_OFFBOARD_LOCAL_BASE = 14580
PX4_MAX_INSTANCE = 9
SWARM_REMOTE_BASE = 20000
SWARM_LOCAL_BASE = 25000
GCS_LOCAL_BASE = 18570
GCS_REMOTE_PORT = 14550
MAX_INSTANCE = 999

AUTOPILOT_COMPONENT_ID = 1
GROUND_SYSTEM_ID = 255
GROUND_COMPONENT_ID = 190
MAX_SYSTEM_ID = 254

#: With ``--base-port B`` every instance uses remote ``B + I`` and local
#: ``B + BASE_LOCAL_OFFSET + I``.
BASE_LOCAL_OFFSET = 5000


@dataclass(frozen=True)
class PortPlan:
    """Port numbers of every instance; the defaults are the scheme described above.

    ``base_port`` (optional) replaces both schemes by one: remote ``base_port + I``, local
    ``base_port + BASE_LOCAL_OFFSET + I`` for every instance.
    """

    px4_remote_base: int = PX4_OFFBOARD_REMOTE_BASE
    px4_local_base: int = PX4_OFFBOARD_LOCAL_BASE
    px4_max_instance: int = PX4_MAX_INSTANCE
    swarm_remote_base: int = SWARM_REMOTE_BASE
    swarm_local_base: int = SWARM_LOCAL_BASE
    gcs_local_base: int = GCS_LOCAL_BASE
    gcs_remote_port: int = GCS_REMOTE_PORT
    max_instance: int = MAX_INSTANCE
    base_port: int | None = None

    def _check(self, instance: int) -> None:
        if not 0 <= instance <= self.max_instance:
            raise ValueError(f"instance must be in 0..{self.max_instance}, got {instance}")

    def offboard_local(self, instance: int) -> int:
        """UDP port the airframe binds for the offboard / ground link."""
        self._check(instance)
        if self.base_port is not None:
            return _port(self.base_port + BASE_LOCAL_OFFSET + instance)
        if instance <= self.px4_max_instance:
            return _port(self.px4_local_base + instance)
        return _port(self.swarm_local_base + instance)

    def offboard_remote(self, instance: int) -> int:
        """UDP port on the ground host the airframe sends to (the ground agent listens here)."""
        self._check(instance)
        if self.base_port is not None:
            return _port(self.base_port + instance)
        if instance <= self.px4_max_instance:
            return _port(self.px4_remote_base + instance)
        return _port(self.swarm_remote_base + instance)

    def gcs_local(self, instance: int) -> int:
        self._check(instance)
        return _port(self.gcs_local_base + instance)

    def gcs_remote(self, instance: int) -> int:
        self._check(instance)
        return self.gcs_remote_port

    def all_ports(self, n_instances: int, gcs: bool = True) -> list[tuple[int, str, int]]:
        """``(instance, role, port)`` of every bound or target port of instances 0..n-1."""
        out = []
        for i in range(n_instances):
            out.append((i, "offboard_local", self.offboard_local(i)))
            out.append((i, "offboard_remote", self.offboard_remote(i)))
            if gcs:
                out.append((i, "gcs_local", self.gcs_local(i)))
        return out

    def collisions(self, n_instances: int, gcs: bool = True) -> list[tuple[int, list]]:
        """Ports used by more than one (instance, role) of a swarm (the GCS remote is shared
        on purpose and excluded; a port equal to it is reported)."""
        seen: dict[int, list] = {}
        for i, role, port in self.all_ports(n_instances, gcs):
            seen.setdefault(port, []).append((i, role))
        if gcs:
            seen.setdefault(self.gcs_remote_port, []).append((None, "gcs_remote"))
        return sorted((p, users) for p, users in seen.items() if len(users) > 1)


DEFAULT_PORTS = PortPlan()


def _port(p: int) -> int:
    if not 1 <= p <= 65535:
        raise ValueError(f"port {p} out of range 1..65535")
    return p


def system_id(instance: int) -> int:
    """MAVLink system id of an instance: ``I + 1``."""
    sid = instance + 1
    if not 1 <= sid <= MAX_SYSTEM_ID:
        raise ValueError(
            f"instance {instance} has no default system id (1..{MAX_SYSTEM_ID}); give --sysid")
    return sid


def offboard_local_port(instance: int, plan: PortPlan = DEFAULT_PORTS) -> int:
    return plan.offboard_local(instance)


def offboard_remote_port(instance: int, plan: PortPlan = DEFAULT_PORTS) -> int:
    return plan.offboard_remote(instance)


def gcs_local_port(instance: int, plan: PortPlan = DEFAULT_PORTS) -> int:
    return plan.gcs_local(instance)
