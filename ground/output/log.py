"""Simulation log format: a plain CSV file, streamed while a run goes, read back with numpy.

Layout
======
One header line of comma-separated column names, then one line per logged sample, numbers
written with ``'%.10g'`` (10 significant digits; ``nan``/``inf`` are written as such). No
comment lines, no index column. Aircraft ids are 1-based: aircraft ``k`` is the paper's
aircraft ``k``.

Frames: all positions, velocities and forces are in the paper's earth frame (z up, not NED).
Body rates are in the body frame. Quaternions are Hamilton, scalar first, body -> earth
(``R1(q)`` of the paper's (2)).

Columns, in this order:

``t_s``
    simulation time, s.

then for each aircraft ``k = 1..N`` (per-aircraft suffixes, in order, are
:data:`AIRCRAFT_FIELDS`):

=====================  ======  ==========================================================
column                 unit    meaning
=====================  ======  ==========================================================
``a{k}_x_m``           m       position eta_1 x, earth frame
``a{k}_y_m``           m       position y, earth frame
``a{k}_z_m``           m       position z (up), earth frame
``a{k}_vx_m_s``        m/s     velocity v_1 x, earth frame
``a{k}_vy_m_s``        m/s     velocity y, earth frame
``a{k}_vz_m_s``        m/s     velocity z, earth frame
``a{k}_qw``            1       attitude quaternion scalar part q0 (body -> earth)
``a{k}_qx``            1       quaternion vector part q1
``a{k}_qy``            1       quaternion vector part q2
``a{k}_qz``            1       quaternion vector part q3
``a{k}_roll_rad``      rad     principal ZYX roll phi of the quaternion, in (-pi, pi]
``a{k}_pitch_rad``     rad     principal ZYX pitch theta, in [-pi/2, pi/2]
``a{k}_yaw_rad``       rad     principal ZYX yaw psi, in (-pi, pi]
``a{k}_p_rad_s``       rad/s   body rate omega x, body frame
``a{k}_q_rad_s``       rad/s   body rate omega y, body frame
``a{k}_r_rad_s``       rad/s   body rate omega z, body frame
``a{k}_f1_n``          N       rotor 1 thrust f_k1 (signed; may reach ~1e8 in magnitude in
                               the exact, reference-quality mode)
``a{k}_f2_n``          N       rotor 2 thrust
``a{k}_f3_n``          N       rotor 3 thrust
``a{k}_f4_n``          N       rotor 4 thrust
``a{k}_ex_m``          m       position error eta_1 - eta_1d, x, earth frame
``a{k}_ey_m``          m       position error y
``a{k}_ez_m``          m       position error z
``a{k}_yaw_err_rad``   rad     yaw error psi - psi_d wrapped to (-pi, pi]
``a{k}_att_err_rad``   rad     attitude error: rotation angle between the attitude and the
                               desired attitude, in [0, pi]
``a{k}_rep_x``         ctl     repulsive force Omega_i^Re = -sum_j beta'_ij eta_1ij of the
                               paper's Fig. 3A, x, earth frame ('ctl': in the units of
                               the controller's Omega_i, not a physical force)
``a{k}_rep_y``         ctl     repulsive force y
``a{k}_rep_z``         ctl     repulsive force z
=====================  ======  ==========================================================

then the swarm columns:

``V1``
    Lyapunov function V_1 of the paper's (33) (controller units).
``V2``
    Lyapunov function V_2 of the paper's (60)/(78) (controller units).
``min_sep_m``
    smallest pairwise distance ||eta_1i - eta_1j|| over all pairs, m.

Optional extra columns of any (comma- and whitespace-free) name may follow, e.g.
``a{k}_sat`` (a saturation flag). Readers keep unknown columns and give them back by name.

Writing
=======
:class:`LogWriter` streams rows to ``<path>.partial`` and renames it to ``<path>`` only on a
clean :meth:`LogWriter.close`, so a run that crashed never leaves a file that looks like a
complete log (its ``.partial`` file stays for post-mortems).
"""

from __future__ import annotations

import os
import re
import warnings
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO

import numpy as np

POSITION_FIELDS = ("x_m", "y_m", "z_m")
VELOCITY_FIELDS = ("vx_m_s", "vy_m_s", "vz_m_s")
QUATERNION_FIELDS = ("qw", "qx", "qy", "qz")
EULER_FIELDS = ("roll_rad", "pitch_rad", "yaw_rad")
BODY_RATE_FIELDS = ("p_rad_s", "q_rad_s", "r_rad_s")
THRUST_FIELDS = ("f1_n", "f2_n", "f3_n", "f4_n")
POSITION_ERROR_FIELDS = ("ex_m", "ey_m", "ez_m")
REPULSION_FIELDS = ("rep_x", "rep_y", "rep_z")
AIRCRAFT_FIELDS: tuple[str, ...] = (
    *POSITION_FIELDS, *VELOCITY_FIELDS, *QUATERNION_FIELDS, *EULER_FIELDS, *BODY_RATE_FIELDS,
    *THRUST_FIELDS, *POSITION_ERROR_FIELDS, "yaw_err_rad", "att_err_rad", *REPULSION_FIELDS,
)
"""Per-aircraft column suffixes, in file order; column name is ``f"a{k}_{suffix}"``."""

SWARM_FIELDS: tuple[str, ...] = ("V1", "V2", "min_sep_m")
"""Swarm-wide columns following the per-aircraft blocks."""

NUMBER_FORMAT = "%.10g"
PARTIAL_SUFFIX = ".partial"

_NAME_RE = re.compile(r"^[^,\s]+$")
_AIRCRAFT_X_RE = re.compile(r"^a(\d+)_x_m$")


class LogFormatError(ValueError):
    """A log file that does not follow the format above (the message names the file)."""


def log_columns(n_aircraft: int, extra: Sequence[str] = ()) -> list[str]:
    """All column names of a log for ``n_aircraft`` aircraft, in file order, plus ``extra``."""
    if n_aircraft < 1:
        raise ValueError(f"n_aircraft must be >= 1, got {n_aircraft}")
    cols = ["t_s"]
    for k in range(1, n_aircraft + 1):
        cols.extend(f"a{k}_{f}" for f in AIRCRAFT_FIELDS)
    cols.extend(SWARM_FIELDS)
    cols.extend(extra)
    _check_names(cols)
    return cols


def _check_names(columns: Sequence[str]) -> None:
    bad = [c for c in columns if not _NAME_RE.match(c)]
    if bad:
        raise ValueError(f"column names must be non-empty without commas/whitespace: {bad}")
    dup = sorted(c for c, n in Counter(columns).items() if n > 1)
    if dup:
        raise ValueError(f"duplicate column names: {dup}")


def partial_path(path: Path) -> Path:
    """Where :class:`LogWriter` writes ``path`` while the run is in progress."""
    path = Path(path)
    return path.with_name(path.name + PARTIAL_SUFFIX)


class LogWriter:
    """Streaming CSV log writer.

    Rows go to ``<path>.partial`` (flushed after every :meth:`write_rows` so a crash loses at
    most the batch in flight); :meth:`close` renames it to ``path``. Used as a context
    manager, an exception inside the ``with`` block closes the file but keeps the
    ``.partial`` name.
    """

    def __init__(self, path: Path, columns: list[str]) -> None:
        self.path = Path(path)
        self.columns = list(columns)
        if not self.columns:
            raise ValueError("a log needs at least one column")
        _check_names(self.columns)
        self.partial = partial_path(self.path)
        self.partial.parent.mkdir(parents=True, exist_ok=True)
        self._fh: IO[str] | None = open(self.partial, "w", encoding="ascii", newline="\n")
        self._fh.write(",".join(self.columns) + "\n")
        self._fh.flush()
        self.rows_written = 0
        self.closed = False

    @property
    def ncols(self) -> int:
        return len(self.columns)

    def write_rows(self, rows: np.ndarray) -> None:
        """Append rows, shape ``(k, ncols)`` (a 1-D array is one row)."""
        if self._fh is None:
            raise ValueError(f"{self.partial}: write to a closed LogWriter")
        arr = np.asarray(rows, dtype=float)
        if arr.ndim == 1:
            arr = arr[None, :]
        if arr.ndim != 2 or arr.shape[1] != self.ncols:
            raise ValueError(
                f"{self.partial}: rows must have shape (k, {self.ncols}), got {arr.shape}"
            )
        if arr.shape[0] == 0:
            return
        np.savetxt(self._fh, arr, fmt=NUMBER_FORMAT, delimiter=",")
        self._fh.flush()
        self.rows_written += arr.shape[0]

    def _close_file(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def close(self) -> None:
        """Finish the log: close the file and rename ``.partial`` to the final path."""
        if self.closed:
            return
        self._close_file()
        os.replace(self.partial, self.path)  # atomic on POSIX; overwrites an old log
        self.closed = True

    def abort(self) -> None:
        """Close the file without renaming: the log stays ``.partial``."""
        self._close_file()
        self.closed = True

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


@dataclass
class Log:
    """A log held in memory: ``data[row, col]`` with ``columns[col]`` naming the column."""

    columns: list[str]
    data: np.ndarray
    n_aircraft: int
    _index: dict[str, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.data = np.asarray(self.data, dtype=float)
        if self.data.ndim != 2 or self.data.shape[1] != len(self.columns):
            raise ValueError(
                f"data shape {self.data.shape} does not match {len(self.columns)} columns"
            )
        self._index = {c: i for i, c in enumerate(self.columns)}

    # --- generic access -------------------------------------------------------------
    def has(self, name: str) -> bool:
        return name in self._index

    def col(self, name: str) -> np.ndarray:
        """One column by name (a view into ``data``)."""
        try:
            return self.data[:, self._index[name]]
        except KeyError:
            raise KeyError(f"no column {name!r} in log") from None

    def aircraft(self, k: int, field: str) -> np.ndarray:
        """Column ``a{k}_{field}`` of 1-based aircraft ``k`` (``field`` e.g. ``"x_m"``)."""
        if not 1 <= k <= self.n_aircraft:
            raise IndexError(f"aircraft id {k} not in 1..{self.n_aircraft}")
        return self.col(f"a{k}_{field}")

    def _stack(self, fields: Sequence[str]) -> np.ndarray:
        """(rows, N, len(fields)) array of per-aircraft fields."""
        idx = [[self._index[f"a{k}_{f}"] for f in fields] for k in range(1, self.n_aircraft + 1)]
        return self.data[:, np.asarray(idx)]

    @property
    def t(self) -> np.ndarray:
        """Time, s."""
        return self.col("t_s")

    @property
    def rows(self) -> int:
        return self.data.shape[0]

    @property
    def extra_columns(self) -> list[str]:
        """Columns beyond the standard layout, in file order."""
        std = set(log_columns(self.n_aircraft))
        return [c for c in self.columns if c not in std]

    # --- per-aircraft stacks (rows, N, m) -------------------------------------------
    def positions(self) -> np.ndarray:
        """Earth-frame positions, m, (rows, N, 3)."""
        return self._stack(POSITION_FIELDS)

    def velocities(self) -> np.ndarray:
        """Earth-frame velocities, m/s, (rows, N, 3)."""
        return self._stack(VELOCITY_FIELDS)

    def quaternions(self) -> np.ndarray:
        """Hamilton scalar-first quaternions, (rows, N, 4)."""
        return self._stack(QUATERNION_FIELDS)

    def euler(self) -> np.ndarray:
        """Principal ZYX (roll, pitch, yaw), rad, (rows, N, 3)."""
        return self._stack(EULER_FIELDS)

    def body_rates(self) -> np.ndarray:
        """Body-frame rates (p, q, r), rad/s, (rows, N, 3)."""
        return self._stack(BODY_RATE_FIELDS)

    def thrusts(self) -> np.ndarray:
        """Rotor thrusts f1..f4, N, (rows, N, 4)."""
        return self._stack(THRUST_FIELDS)

    def position_errors(self) -> np.ndarray:
        """eta_1 - eta_1d, m, earth frame, (rows, N, 3)."""
        return self._stack(POSITION_ERROR_FIELDS)

    def yaw_errors(self) -> np.ndarray:
        """Wrapped psi - psi_d, rad, (rows, N)."""
        return self._stack(("yaw_err_rad",))[:, :, 0]

    def attitude_errors(self) -> np.ndarray:
        """Attitude error angle, rad, (rows, N)."""
        return self._stack(("att_err_rad",))[:, :, 0]

    def repulsion(self) -> np.ndarray:
        """Repulsive force Omega_i^Re, earth frame, (rows, N, 3)."""
        return self._stack(REPULSION_FIELDS)


def _infer_n_aircraft(columns: Sequence[str]) -> int:
    ids = sorted(int(m.group(1)) for c in columns if (m := _AIRCRAFT_X_RE.match(c)))
    n = 0
    while n < len(ids) and ids[n] == n + 1:  # ids must be 1..N without gaps
        n += 1
    return n


def read_log(path: Path) -> Log:
    """Read a log written by :class:`LogWriter`; unknown extra columns are kept.

    Raises :class:`LogFormatError` (naming ``path``) if the header or any row is malformed,
    and ``FileNotFoundError`` if there is no such file.
    """
    path = Path(path)
    with open(path, encoding="ascii", errors="replace") as fh:
        header = fh.readline()
        if not header.strip():
            raise LogFormatError(f"{path}: empty file or missing header line")
        columns = [c.strip() for c in header.strip().split(",")]
        try:
            _check_names(columns)
        except ValueError as e:
            raise LogFormatError(f"{path}: bad header: {e}") from None
        if columns[0] != "t_s":
            raise LogFormatError(f"{path}: first column must be 't_s', got {columns[0]!r}")
        n = _infer_n_aircraft(columns)
        if n == 0:
            raise LogFormatError(f"{path}: header has no aircraft columns (a1_x_m, ...)")
        missing = [c for c in log_columns(n) if c not in set(columns)]
        if missing:
            shown = ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else "")
            raise LogFormatError(f"{path}: header lacks {len(missing)} column(s): {shown}")
        try:
            with warnings.catch_warnings():
                # a header-only log (a run stopped before its first sample) is valid
                warnings.filterwarnings("ignore", "loadtxt: input contained no data")
                data = np.loadtxt(fh, delimiter=",", dtype=float, ndmin=2)
        except ValueError as e:
            # numpy's message gives the line (counted after the header) and the problem
            raise LogFormatError(f"{path}: malformed data: {e}") from None
    if data.size == 0:
        data = np.empty((0, len(columns)))
    if data.shape[1] != len(columns):
        raise LogFormatError(
            f"{path}: rows have {data.shape[1]} values but the header names {len(columns)}"
        )
    return Log(columns=columns, data=data, n_aircraft=n)
