"""The parameter table (protocol.params) against a running vehicle: every parameter is
readable, the stand-alone defaults are the table's, and PARAM_SET enforces the table's
ranges exactly (boundaries accepted or refused as declared)."""

from __future__ import annotations

import math

import numpy as np

from protocol.params import COUNTER_NAMES, PARAM_INDEX, PARAMS

#: values just inside an exclusive minimum; the rate rule needs a physics rate >= the
#: control rate (250 Hz), so that boundary is checked with the lowest rate the rule allows
_JUST_ABOVE = {"QS_PHYS_RATE": 250.0}
_TINY = 2.0 ** -10  # exact in float32
#: table boundaries a structural check refuses: J not positive definite, QS_FMIN >= QS_FMAX
_STRUCTURAL = {("QS_IXY", -100.0), ("QS_IXY", 100.0), ("QS_IXZ", -100.0), ("QS_IXZ", 100.0),
               ("QS_IYZ", -100.0), ("QS_IYZ", 100.0), ("QS_FMIN", 1000.0)}


def _f32(x: float) -> float:
    return float(np.float32(x))


def test_every_parameter_is_readable_with_the_tables_defaults(airframe):
    c = airframe.client
    listed = c.params()
    assert set(listed) == {p.name for p in PARAMS}
    for p in PARAMS:
        v = c.param_get(p.name)
        assert v == listed[p.name] or p.name in COUNTER_NAMES, p.name
        if p.name not in COUNTER_NAMES:
            assert v == _f32(p.default), p.name
    c.send(c.mav.param_request_read_encode(1, 1, b"", len(PARAMS) - 1))
    last = c.wait("PARAM_VALUE", cond=lambda m: m.param_index == len(PARAMS) - 1)
    assert last.param_id == PARAMS[-1].name and last.param_count == len(PARAMS)


def _cases(p) -> tuple[list[float], list[float]]:
    """(values the table accepts, values it refuses) at the boundaries of ``p``."""
    lo, hi = p.minimum, p.maximum
    accepted: list[float] = []
    refused = [math.nan, math.inf, -math.inf]
    if math.isfinite(lo):
        refused.append(lo - 1.0)
        if p.minimum_exclusive:
            refused.append(lo)
            accepted.append(_JUST_ABOVE.get(p.name, lo + _TINY))
        else:
            accepted.append(lo)
    if math.isfinite(hi):
        accepted.append(hi)
        refused.append(hi + 1.0)
    if p.kind == "int":
        refused.append(0.5 * (lo + hi) if math.isfinite(lo + hi) else 0.5)
    return accepted, refused


def test_param_set_enforces_the_tables_ranges(airframe):
    c = airframe.client
    n_refused = 0
    for p in PARAMS:
        before = c.param_get(p.name)
        if not p.writable:  # (counters move meanwhile: a value they do not hold)
            got = c.param_set(p.name, 12345.0)
            assert got != 12345.0 and (got == before or p.name in COUNTER_NAMES), p.name
            n_refused += 1
            continue
        accepted, refused = _cases(p)
        for x in refused:
            assert c.param_set(p.name, x) == before, (p.name, x)
            n_refused += 1
        for x in accepted:
            if (p.name, x) in _STRUCTURAL:
                assert c.param_set(p.name, x) == before, (p.name, x)
                n_refused += 1
                continue
            assert c.param_set(p.name, x) == _f32(x), (p.name, x)
            assert c.param_get(p.name) == _f32(x), (p.name, x)
            assert c.param_set(p.name, p.default) == _f32(p.default), p.name  # restore
    assert c.param_get("QS_RX_RANGE") == n_refused
    # the structural checks the table cannot express
    assert c.param_set("QS_FMIN", 4.0) == 0.0  # not below QS_FMAX
    assert c.param_set("QS_FMAX", 0.0) == 4.0
    assert c.param_set("QS_IXY", 0.01) == 0.0  # J would not be positive definite
    assert c.param_set("QS_PHYS_RATE", 600.0) == 1000.0  # not a multiple of 250 Hz
    assert c.param_set("QS_CTRL_RATE", 300.0) == 250.0  # not whole microseconds / multiple
    # the motor lag: 0 or at least one physics step (1 ms at 1 kHz), also when the rate moves
    assert c.param_set("QS_MOTOR_TAU", 1e-4) == 0.0
    assert c.param_set("QS_MOTOR_TAU", 0.002) == _f32(0.002)
    assert c.param_set("QS_PHYS_RATE", 250.0) == 1000.0  # 4 ms step > tau: unstable
    assert c.param_set("QS_PHYS_RATE", 500.0) == 500.0  # 2 ms step = tau: allowed
    assert c.param_set("QS_MOTOR_TAU", 0.001) == _f32(0.002)  # now below one step
    assert c.param_get("QS_RX_RANGE") == n_refused + 8
    assert PARAM_INDEX["QS_MASS"] == 0
