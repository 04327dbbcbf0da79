"""argparse types shared by every command: refuse a bad value with a clear message
(argparse exits 2) before anything runs."""

from __future__ import annotations

import argparse
import math


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def duration_s(text: str) -> float:
    """argparse type of every --duration: simulated seconds, finite and > 0 (exit 2 if not)."""
    return _finite_positive(text, "seconds")


def rate_hz(text: str) -> float:
    """argparse type of a rate: finite and > 0 hertz."""
    return _finite_positive(text, "Hz")


def _finite_positive(text: str, unit: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of {unit}, got {text!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise argparse.ArgumentTypeError(f"must be a finite number of {unit} > 0, got {text}")
    return v
