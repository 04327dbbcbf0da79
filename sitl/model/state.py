"""The state layout of one aircraft: 13 floats in the paper's frames, SI units.

``[x, y, z, vx, vy, vz, q0, q1, q2, q3, p, q, r]``: position and velocity in the paper's
earth frame (x East, y North, z Up; m, m/s), the unit quaternion body -> earth (Hamilton,
scalar first) and the body rates (FLU, rad/s). A swarm is an ``(N, 13)`` array. Index
with these names, never with raw slices.

Pure data: no I/O.
"""

from __future__ import annotations

STATE_SIZE = 13
POS = slice(0, 3)
VEL = slice(3, 6)
QUAT = slice(6, 10)
RATE = slice(10, 13)
#: index of the altitude (z up) inside the state
Z = 2
#: first index of each block, for compiled kernels that index element by element
POS0, VEL0, QUAT0, RATE0 = 0, 3, 6, 10

__all__ = ["STATE_SIZE", "POS", "VEL", "QUAT", "RATE", "Z", "POS0", "VEL0", "QUAT0", "RATE0"]
