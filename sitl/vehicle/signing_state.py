"""The vehicle's signing replay state on disk: last timestamps that survive a restart.

The signing verifier (``protocol.signing.StreamVerifier``) refuses a frame whose timestamp
is not newer than the last one of its (link, system, component) stream. Kept in memory only,
a restarted vehicle would accept a genuine signed command captured before the restart (for
60 s, ``NEW_STREAM_MAX_AGE``). So the vehicle keeps the streams' last timestamps in a small
JSON file and loads it at start-up::

    {"version": 1, "clean": true, "saved_at": signing timestamp of the write,
     "streams": [[link_id, sysid, compid, timestamp], ...]}

* written atomically (a temporary file of mode 0600 in the same directory, then a rename),
  at most every ``SAVE_INTERVAL_S`` while frames are accepted, and on exit (``clean``);
* after an unclean end (killed, crashed) each stream's last timestamp is raised by
  ``UNCLEAN_MARGIN`` on loading: frames accepted after the last periodic save are refused
  too (a genuine sender's next frames carry its current time, later than that);
* a stream not in the file must start after ``saved_at`` (+ the margin after an unclean
  end): a frame of a stream first seen just before a kill, not saved yet, is refused too
  (a sender whose clock lags ours by more than that waits out the lag once);
* a missing file is a first start; an unreadable or malformed one is logged and ignored.

Where (``default_state_path``): ``--signing-state FILE``; else ``<keyfile>.sysid<N>.streams.json``
next to the key file when that directory is writable; else
``$XDG_STATE_HOME/quadswarm/signing-<key fingerprint>-sysid<N>.streams.json`` (default
``~/.local/state``). One file per system id: the airframes of a swarm share one key file.

I/O: this one file.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from pathlib import Path

from protocol.signing import StreamVerifier, signing_timestamp

log = logging.getLogger("quadswarm.airframe")

STATE_VERSION = 1
SAVE_INTERVAL_S = 1.0  # at most one write a second: the file is rewritten, not appended
#: timestamps (10 us units) a stream may have advanced after the last periodic save: two
#: save intervals (the save runs with the loop's wall-clock duties, up to 0.25 s late)
UNCLEAN_MARGIN = int(2 * SAVE_INTERVAL_S * 1e5)
MAX_STATE_BYTES = 1 << 20  # a larger file is not ours


def default_state_path(key_file: str | None, key: bytes, sysid: int,
                       environ: dict | None = None) -> Path:
    """Where the replay state of vehicle ``sysid`` lives by default (module docstring)."""
    env = os.environ if environ is None else environ
    if key_file:
        kf = Path(key_file)
        if os.access(kf.resolve().parent, os.W_OK):
            return kf.with_name(f"{kf.name}.sysid{sysid}.streams.json")
    base = env.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    fingerprint = hashlib.sha256(b"quadswarm-signing-state" + key).hexdigest()[:12]
    return Path(base) / "quadswarm" / f"signing-{fingerprint}-sysid{sysid}.streams.json"


class SigningState:
    """The replay state file of one verifier (module docstring)."""

    def __init__(self, path: str | Path, verifier: StreamVerifier) -> None:
        self.path = Path(path)
        self.verifier = verifier
        self.saved_accepted = -1  # ``verifier.accepted`` at the last save
        self.next_save = 0.0
        self.failed = False  # a write failed (logged once)

    def load(self) -> int:
        """Restore the saved timestamps; the number of streams restored."""
        try:
            raw = self.path.read_bytes()[:MAX_STATE_BYTES + 1]
        except FileNotFoundError:
            return 0
        except OSError as exc:
            log.warning("signing state %s not read: %s", self.path, exc)
            return 0
        try:
            doc = json.loads(raw) if len(raw) <= MAX_STATE_BYTES else None
        except (ValueError, UnicodeDecodeError):
            doc = None
        if not (isinstance(doc, dict) and doc.get("version") == STATE_VERSION
                and isinstance(doc.get("streams"), list)):
            log.warning("signing state %s: not a version %d state file, ignored", self.path,
                        STATE_VERSION)
            return 0
        margin = 0 if doc.get("clean") is True else UNCLEAN_MARGIN
        n = self.verifier.restore(doc["streams"], margin, doc.get("saved_at", 0))
        log.info("signing state %s: %d streams restored%s", self.path, n,
                 "" if margin == 0 else " (unclean end: +2 s margin)")
        return n

    def save(self, clean: bool = False) -> bool:
        """Write the state now (atomically, mode 0600); False if it could not be written."""
        doc = {"version": STATE_VERSION, "clean": clean, "saved_at": signing_timestamp(),
               "streams": self.verifier.snapshot()}
        data = json.dumps(doc, separators=(",", ":")).encode()
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            try:
                os.write(fd, data)
            finally:
                os.close(fd)
            os.replace(tmp, self.path)
        except OSError as exc:
            if clean and isinstance(exc, FileNotFoundError):  # at exit, the directory is
                log.info("signing state %s: directory gone, not kept", self.path)  # gone
            elif not self.failed:
                log.error("signing state %s not written: %s", self.path, exc)
            self.failed = True
            try:
                tmp.unlink()
            except OSError:
                pass
            return False
        self.saved_accepted = self.verifier.accepted
        return True

    def open(self) -> int:
        """At start-up: :meth:`load`, then mark the file as in use (not clean) at once, so a
        kill before the first periodic save still gets the margin. Streams restored."""
        n = self.load()
        try:  # (only here: a directory removed meanwhile, e.g. a run's secrets, stays so)
            self.path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        except OSError as exc:
            log.error("signing state directory %s: %s", self.path.parent, exc)
        self.save(clean=False)
        return n

    def maybe_save(self, now: float | None = None) -> None:
        """Save if frames were accepted since the last save and the interval has passed."""
        now = time.monotonic() if now is None else now
        if now < self.next_save or self.verifier.accepted == self.saved_accepted:
            return
        self.next_save = now + SAVE_INTERVAL_S
        self.save()


__all__ = ["SigningState", "default_state_path", "SAVE_INTERVAL_S", "UNCLEAN_MARGIN",
           "STATE_VERSION"]
