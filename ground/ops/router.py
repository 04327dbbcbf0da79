"""``quadswarm router``: a Zenoh router in a zenoh-python session (no zenohd needed).

    quadswarm router --config docker/zenoh-router.json5 [--listen tcp/10.0.0.1:7447 ...]

Opens a session in router mode from the same JSON5 file the compose deployment gives the
official ``eclipse/zenoh`` image's ``zenohd``; ``--listen`` (repeatable) replaces the file's
listen endpoints. Prints one line to stdout once the listeners are bound,
``quadswarm-router ready zid=.. listen=EP[,EP...]``, then routes until SIGTERM or SIGINT and
exits 0.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

import zenoh


def router_config(config_file: str | None, listen: list[str] | None = None) -> zenoh.Config:
    """The router's Zenoh config: ``config_file`` (if any) in router mode, ``listen``
    replacing its listen endpoints."""
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", '"router"')
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return conf


def add_router_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, metavar="FILE",
                   help="Zenoh JSON5 config (docker/zenoh-router.json5)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT", default=None,
                   help="listen endpoint, e.g. tcp/0.0.0.0:7447 (repeatable; replaces the "
                        "config's)")


def main_router(args: argparse.Namespace) -> int:
    stop = threading.Event()

    def on_signal(signum, frame) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            conf = router_config(args.config, args.listen)
            endpoints = json.loads(conf.get_json("listen/endpoints"))
            session = zenoh.open(conf)  # returns once every listener is bound (or raises)
        except Exception as exc:  # noqa: BLE001 - zenoh raises ZError, a plain Exception
            print(f"quadswarm router: no router session from {args.config}"
                  f"{' listening on ' + ','.join(args.listen) if args.listen else ''}: {exc}",
                  file=sys.stderr)
            return 2
        try:
            print(f"quadswarm-router ready zid={session.info.zid()} "
                  f"listen={','.join(map(str, endpoints))}", flush=True)
            # wake up now and then: the signal handler runs between bytecodes
            while not stop.wait(0.5):
                pass
        finally:
            session.close()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return 0

