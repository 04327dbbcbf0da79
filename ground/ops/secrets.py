"""Secrets of a run or a deployment: the MAVLink signing key and the Zenoh identities.

Everything here is generated, never shipped: :func:`write_run_secrets` for ``quadswarm run``
(a private temporary directory of the run, removed at its end) and
:func:`write_deployment_secrets` for ``quadswarm compose`` (``docker/secrets/``, gitignored,
handed to the services as compose secrets). Files are created with mode 0600 in a
directory of mode 0700; a file that exists is never opened for writing by someone else
first (``O_EXCL``).

Zenoh (eclipse-zenoh 1.10): user/password authentication (``transport.auth.usrpwd``: every
session presents a user and password, the listening side checks them against a dictionary
file ``user:password`` per line) and access control (``access_control``: default deny;
per user, ``put`` only on the state keys of the aircraft that user's ground process hosts
and on the swarm status, liveliness tokens only on those aircraft's ``alive`` keys;
subscriptions and deliveries on ``quadswarm/**`` for every authenticated user). The rules
are enforced by the node that holds them (the run's listening ground process, the
deployment's router) on what it receives from each authenticated peer (``ingress``).
Key expressions use ``*`` for the swarm name, so one configuration serves any
``--swarm``. See docs/security.md for the threat model.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from protocol.ports import system_id

#: bytes of a MAVLink 2 signing key (the protocol's secret key length)
SIGNING_KEY_BYTES = 32
#: bytes of randomness in a Zenoh password (256 bits, like the signing key)
PASSWORD_BYTES = 32

SIGNING_KEY_NAME = "quadswarm-signing-key"
ZENOH_USERS_NAME = "quadswarm-zenoh-users"

#: what every authenticated session may do: subscribe, declare liveliness subscribers and
#: query liveliness (ingress); be sent samples, tokens and replies (egress)
_READ_IN = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_READ_OUT = ["put", "delete", "liveliness_token", "reply", "declare_subscriber",
             "declare_liveliness_subscriber", "liveliness_query"]
ALL_KEYS = "quadswarm/**"


def state_pattern(aircraft_id: int) -> str:
    """The state key of an aircraft in any swarm (protocol.zenoh_schema.state_key)."""
    return f"quadswarm/*/aircraft/{aircraft_id}/state"


def alive_pattern(aircraft_id: int) -> str:
    return f"quadswarm/*/aircraft/{aircraft_id}/alive"


STATUS_PATTERN = "quadswarm/*/status"


@dataclass(frozen=True)
class ZenohUser:
    """One Zenoh identity: a ground process (``aircraft``: the ids it hosts and may publish)
    or a read-only observer (``aircraft`` empty, ``status`` False)."""

    name: str
    password: str
    aircraft: tuple[int, ...] = ()
    status: bool = True  # may publish the swarm status (ground processes do)


def new_password() -> str:
    return secrets.token_urlsafe(PASSWORD_BYTES)


def access_control(users: list[ZenohUser]) -> dict:
    """The ``access_control`` section: default deny, one subject and policy per user."""
    rules: list[dict] = [
        {"id": "read-in", "messages": _READ_IN, "flows": ["ingress"], "permission": "allow",
         "key_exprs": [ALL_KEYS]},
        {"id": "read-out", "messages": _READ_OUT, "flows": ["egress"], "permission": "allow",
         "key_exprs": [ALL_KEYS]},
    ]
    subjects, policies = [], []
    for u in users:
        own = [state_pattern(i) for i in u.aircraft] + ([STATUS_PATTERN] if u.status else [])
        ids = ["read-in", "read-out"]
        if own:
            rules.append({"id": f"put-{u.name}", "messages": ["put"], "flows": ["ingress"],
                          "permission": "allow", "key_exprs": own})
            ids.append(f"put-{u.name}")
        if u.aircraft:
            rules.append({"id": f"alive-{u.name}", "messages": ["liveliness_token"],
                          "flows": ["ingress"], "permission": "allow",
                          "key_exprs": [alive_pattern(i) for i in u.aircraft]})
            ids.append(f"alive-{u.name}")
        subjects.append({"id": f"subject-{u.name}", "usernames": [u.name]})
        policies.append({"id": f"policy-{u.name}", "rules": ids,
                         "subjects": [f"subject-{u.name}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def session_config(user: ZenohUser | None, *, users_file: str | None = None,
                   acl_users: list[ZenohUser] | None = None, mode: str | None = None,
                   listen: list[str] | None = None) -> dict:
    """A Zenoh configuration (as a dict, JSON5-compatible) of one session: its own
    credentials (``user``), and when it accepts others (a listening peer, a router) the
    dictionary file and the access rules for ``acl_users``."""
    conf: dict = {"scouting": {"multicast": {"enabled": False}}}
    if mode:
        conf["mode"] = mode
    if listen:
        conf["listen"] = {"endpoints": list(listen)}
    usrpwd: dict = {}
    if user is not None:
        usrpwd.update(user=user.name, password=user.password)
    if users_file:
        usrpwd["dictionary_file"] = users_file
    if usrpwd:
        conf["transport"] = {"auth": {"usrpwd": usrpwd}}
    if acl_users is not None:
        conf["access_control"] = access_control(acl_users)
    return conf


def users_dictionary(users: list[ZenohUser]) -> str:
    return "".join(f"{u.name}:{u.password}\n" for u in users)


def private_dir(parent: str | Path | None = None, prefix: str = "quadswarm-") -> Path:
    """A new directory only we can enter (mode 0700)."""
    return Path(tempfile.mkdtemp(prefix=prefix, dir=parent))


def write_secret(path: Path, data: bytes | str) -> Path:
    """Create ``path`` with mode 0600 (it must not exist) holding ``data``."""
    raw = data.encode() if isinstance(data, str) else data
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.write(fd, raw)
    finally:
        os.close(fd)
    return path


def new_signing_key() -> bytes:
    return secrets.token_bytes(SIGNING_KEY_BYTES)


def write_json(path: Path, conf: dict) -> Path:
    return write_secret(path, json.dumps(conf, indent=2) + "\n")


@dataclass
class RunSecrets:
    """The files of one ``quadswarm run`` (in ``directory``, removed by :meth:`remove`)."""

    directory: Path
    signing_key_file: Path | None
    ground_zenoh_config: Path | None

    def remove(self) -> None:
        shutil.rmtree(self.directory, ignore_errors=True)


def write_run_secrets(*, signing: bool = True, zenoh_auth: bool = True,
                      ground_aircraft: tuple[int, ...] = (),
                      parent: str | Path | None = None) -> RunSecrets:
    """A private directory with a fresh signing key (``signing``) and, with ``zenoh_auth``,
    the Zenoh users (``ground``, hosting ``ground_aircraft``, and ``observer``, read-only)
    and the ground process's Zenoh config (its credentials, the dictionary, the rules)."""
    d = private_dir(parent, "quadswarm-run-")
    try:
        key = write_secret(d / SIGNING_KEY_NAME, new_signing_key()) if signing else None
        zconf = None
        if zenoh_auth:
            ground = ZenohUser("ground", new_password(), tuple(ground_aircraft))
            observer = ZenohUser("observer", new_password(), (), status=False)
            users = write_secret(d / ZENOH_USERS_NAME, users_dictionary([ground, observer]))
            write_json(d / "quadswarm-zenoh-observer.json5", session_config(observer))
            zconf = write_json(d / "quadswarm-zenoh-ground.json5", session_config(
                ground, users_file=str(users), acl_users=[ground, observer]))
    except BaseException:
        shutil.rmtree(d, ignore_errors=True)
        raise
    return RunSecrets(d, key, zconf)


#: the deployment's secret files (compose secret name = file name; Zenoh reads a config
#: only with a .json5/.json extension); the router's, the ground's and the observer's
#: (read-only, for operators' tools) Zenoh configs
DEPLOYMENT_SECRETS = (SIGNING_KEY_NAME, ZENOH_USERS_NAME, "quadswarm-zenoh-router.json5",
                      "quadswarm-zenoh-ground.json5", "quadswarm-zenoh-observer.json5")


def write_deployment_secrets(directory: Path, n_aircraft: int, *,
                             secrets_path: str = "/run/secrets",
                             listen: str = "tcp/[::]:7447") -> list[Path]:
    """Create the missing files of :data:`DEPLOYMENT_SECRETS` in ``directory`` (mode 0700;
    files 0600); files already there are kept, so regenerating the compose file does not
    change a deployment's credentials (delete them to rotate). ``secrets_path`` is where
    the services see them (compose mounts secrets at /run/secrets/NAME). Returns the files
    written. Existing files must be complete: the set is regenerated only as a whole.
    The ground user hosts instances 0..n_aircraft-1 (aircraft ids 1..n_aircraft)."""
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    present = [n for n in DEPLOYMENT_SECRETS if (directory / n).exists()]
    if present and len(present) == len(DEPLOYMENT_SECRETS):
        return []
    if present:
        raise FileExistsError(f"{directory}: incomplete secrets ({', '.join(present)}): "
                              "remove them to generate a new set")
    ground = ZenohUser("ground", new_password(), tuple(system_id(i) for i in range(n_aircraft)))
    observer = ZenohUser("observer", new_password(), (), status=False)
    users_at = f"{secrets_path.rstrip('/')}/{ZENOH_USERS_NAME}"
    written = [
        write_secret(directory / SIGNING_KEY_NAME, new_signing_key()),
        write_secret(directory / ZENOH_USERS_NAME, users_dictionary([ground, observer])),
        write_json(directory / "quadswarm-zenoh-router.json5", session_config(
            None, mode="router", listen=[listen], users_file=users_at,
            acl_users=[ground, observer])),
        write_json(directory / "quadswarm-zenoh-ground.json5", session_config(ground)),
        write_json(directory / "quadswarm-zenoh-observer.json5", session_config(observer)),
    ]
    return written


__all__ = ["DEPLOYMENT_SECRETS", "RunSecrets", "ZenohUser", "access_control",
           "session_config", "write_deployment_secrets", "write_run_secrets", "write_secret"]
