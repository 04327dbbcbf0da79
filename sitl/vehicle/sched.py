"""The vehicle process's CPU scheduling policy (Linux).

A lockstep vehicle has no wall-clock duty, and the ground sends its command to every
vehicle of the swarm in a row: a woken SCHED_NORMAL vehicle preempts the ground between
those sends and holds the whole swarm's step up, a SCHED_BATCH one does not preempt on
wake-up (it takes the idle core or waits until the ground blocks). Real-time pacing needs
prompt wake-ups, so it keeps the normal policy. Unprivileged on Linux.
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger("quadswarm.airframe")

SCHED_CHOICES = ("auto", "batch", "normal")


def set_scheduling(policy: str, lockstep: bool) -> str:
    """Put this process under the CPU scheduling ``policy`` ("auto": "batch" in lockstep,
    "normal" in real time); the policy in force ("normal" where it cannot be set)."""
    if policy not in SCHED_CHOICES:
        raise ValueError(f"scheduling policy {policy!r}: not one of {', '.join(SCHED_CHOICES)}")
    if policy == "auto":
        policy = "batch" if lockstep else "normal"
    setter = getattr(os, "sched_setscheduler", None)
    if setter is None:
        return "normal"
    want = os.SCHED_BATCH if policy == "batch" else os.SCHED_OTHER
    try:
        setter(0, want, os.sched_param(0))
    except OSError as exc:
        log.warning("scheduling policy %s not set: %s", policy, exc)
        return "normal" if os.sched_getscheduler(0) == os.SCHED_OTHER else "other"
    return policy


__all__ = ["SCHED_CHOICES", "set_scheduling"]
