"""Typed reading of one TOML table of a scenario file, with unknown keys reported.

Every error is a :class:`ground.scenario.model.ScenarioError` naming the file and the
dotted key. Pure parsing: no I/O.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ground.scenario.model import ScenarioError

REQUIRED = object()  # default of a required key


class Table:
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

    def raw(self, k: str, default: Any = REQUIRED) -> Any:
        if k not in self.data:
            if default is REQUIRED:
                raise self.err(k, "required key is missing")
            return default
        self.used.add(k)
        return self.data[k]

    def number(self, k: str, default: Any = REQUIRED) -> float:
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

    def string(self, k: str, default: Any = REQUIRED, choices: tuple[str, ...] = ()) -> str:
        v = self.raw(k, default)
        if not isinstance(v, str):
            raise self.err(k, f"expected a string, got {type(v).__name__} {v!r}")
        if choices and v not in choices:
            raise self.err(k, f"must be one of {', '.join(map(repr, choices))}, got {v!r}")
        return v

    def vector(self, k: str, n: int = 3, default: Any = REQUIRED, scalar_ok: bool = False):
        if k not in self.data and default is not REQUIRED:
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

    def matrix3(self, k: str, default: Any = REQUIRED) -> np.ndarray:
        v = self.raw(k, default)
        if isinstance(v, list) and len(v) == 3 and all(isinstance(r, list) for r in v):
            return np.array([self._vec(k, r, 3) for r in v])
        return np.diag(self._vec(k, v, 3))

    def angle(self, base: str, default: float | None = REQUIRED) -> float:
        """``<base>_rad`` or ``<base>_deg`` (exactly one), in radians."""
        kr, kd = f"{base}_rad", f"{base}_deg"
        if kr in self.data and kd in self.data:
            raise self.err(kd, f"give only one of {kr} and {kd}")
        if kr in self.data:
            return self.number(kr)
        if kd in self.data:
            return math.radians(self.number(kd))
        if default is REQUIRED:
            raise self.err(kr, f"required key is missing (or {kd})")
        return default

    def sub(self, k: str, default_empty: bool = True) -> Table:
        if k not in self.data:
            if not default_empty:
                raise self.err(k, "required table is missing")
            return Table({}, self.key(k), self.file)
        return Table(self.raw(k), self.key(k), self.file)

    def finish(self) -> None:
        extra = [k for k in self.data if k not in self.used]
        if extra:
            raise self.err(extra[0], "unknown key")
