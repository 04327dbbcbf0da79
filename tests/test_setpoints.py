"""Offboard setpoints on the wire <-> the autopilot's setpoint vector (protocol.setpoints)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import sitl.autopilot as ap
from protocol import setpoints as s
from sitl.model.quaternion import R1, quat_from_euler


def test_layout_is_the_autopilots():
    for name in ("SP_POS", "SP_VEL", "SP_ACC", "SP_YAW", "SP_YAWRATE", "SP_Q", "SP_THRUST",
                 "SP_RATES", "SP_SIZE", "AP_IDLE", "AP_POSITION", "AP_ATTITUDE", "AP_RATES"):
        assert getattr(s, name) == getattr(ap, name), name


@pytest.mark.parametrize("euler", [(0.0, 0.0, 0.0), (0.2, -0.1, 1.0), (-0.5, 0.3, -2.5)])
def test_attitude_round_trip_through_the_wire(euler):
    q = np.asarray(quat_from_euler(*euler))
    mask, q_ned, rates, thrust = s.attitude_target_from_paper(q, 0.4, 0.7)
    assert mask == s.ATTITUDE_WITH_YAW_RATE
    q32 = np.asarray(q_ned, np.float32).astype(float)  # as the wire carries it
    kind, sp = s.attitude_target_to_paper(mask, q32, np.asarray(rates, np.float32), 0.4)
    assert kind == s.AP_ATTITUDE
    back = sp[s.SP_Q:s.SP_Q + 4]
    assert abs(abs(float(back @ q)) - 1.0) < 1e-12 + 1e-6
    assert sp[s.SP_YAWRATE] == pytest.approx(0.7, rel=1e-7)
    assert sp[s.SP_THRUST] == 0.4
    # the thrust axis: paper z up of the body, NED's -z of the body
    assert np.allclose(R1(back)[:, 2], R1(q)[:, 2], atol=1e-6)


def test_attitude_without_yaw_rate_and_body_rates():
    mask, q_ned, rates, _ = s.attitude_target_from_paper([1, 0, 0, 0], 0.3, None)
    assert mask == s.ATT_BODY_RATES_IGNORE
    _, sp = s.attitude_target_to_paper(mask, q_ned, rates, 0.3)
    assert math.isnan(sp[s.SP_YAWRATE])
    kind, sp = s.attitude_target_to_paper(s.ATT_ATTITUDE_IGNORE, [0, 0, 0, 0], (0.1, 0.2, 0.3),
                                          0.5)
    assert kind == s.AP_RATES
    assert sp[s.SP_RATES:s.SP_RATES + 3].tolist() == pytest.approx([0.1, -0.2, -0.3])


@pytest.mark.parametrize("args, counter", [
    ((0, [1, 0, 0, 0], (0, 0, 0), math.nan), "QS_RX_RANGE"),
    ((0, [1, 0, 0, 0], (0, 0, 0), -0.1), "QS_RX_RANGE"),
    ((0, [1e-4, 0, 0, 0], (0, 0, 0), 0.5), "QS_RX_RANGE"),
    ((0, [1, 0, 0, math.inf], (0, 0, 0), 0.5), "QS_RX_RANGE"),
    ((0, [1, 0, 0, 0], (0, 0, math.nan), 0.5), "QS_RX_RANGE"),
    ((s.ATT_THRUST_BODY_SET, [1, 0, 0, 0], (0, 0, 0), 0.5), "QS_RX_UNHANDLED"),
    ((s.ATT_THROTTLE_IGNORE, [1, 0, 0, 0], (0, 0, 0), 0.5), "QS_RX_UNHANDLED"),
    ((s.ATT_ATTITUDE_IGNORE | s.ATT_YAW_RATE_IGNORE, [1, 0, 0, 0], (0, 0, 0), 0.5),
     "QS_RX_UNHANDLED"),
])
def test_bad_attitude_setpoints_are_refused(args, counter):
    with pytest.raises(s.SetpointError) as e:
        s.attitude_target_to_paper(*args)
    assert e.value.counter == counter


def test_position_target_frames_and_masks():
    mask = s.POS_IGNORE_VELOCITY | s.POS_IGNORE_ACCELERATION | s.POS_YAW_RATE_IGNORE
    sp = s.position_target_to_paper(s.MAV_FRAME_LOCAL_NED, mask, (1.0, 2.0, -3.0),
                                    (0, 0, 0), (0, 0, 0), 0.0, 0.0, 0.0)
    assert sp[s.SP_POS:s.SP_POS + 3].tolist() == [2.0, 1.0, 3.0]  # NED -> ENU
    assert sp[s.SP_YAW] == pytest.approx(math.pi / 2)  # heading North = paper yaw pi/2
    assert np.isnan(sp[s.SP_VEL:s.SP_VEL + 3]).all() and math.isnan(sp[s.SP_YAWRATE])
    # velocity in BODY_NED: forward 1 m/s while heading East (paper yaw 0) is East
    vmask = s.POS_IGNORE_POSITION | s.POS_IGNORE_ACCELERATION | s.POS_YAW_IGNORE
    sp = s.position_target_to_paper(s.MAV_FRAME_BODY_NED, vmask, (0, 0, 0), (1.0, 0.0, 0.5),
                                    (0, 0, 0), 0.0, 0.2, 0.0)
    assert sp[s.SP_VEL:s.SP_VEL + 3].tolist() == pytest.approx([1.0, 0.0, -0.5], abs=1e-12)
    assert sp[s.SP_YAWRATE] == pytest.approx(-0.2)
    # LOCAL_OFFSET_NED adds to the current position
    sp = s.position_target_to_paper(s.MAV_FRAME_LOCAL_OFFSET_NED, mask, (1.0, 0.0, 0.0),
                                    (0, 0, 0), (0, 0, 0), 0.0, 0.0, 0.0, (5.0, 5.0, 5.0))
    assert sp[s.SP_POS:s.SP_POS + 3].tolist() == [5.0, 6.0, 5.0]


@pytest.mark.parametrize("frame, mask, pos, counter", [
    (s.MAV_FRAME_LOCAL_NED, s.POS_FORCE_SET, (0, 0, 0), "QS_RX_UNHANDLED"),
    (3, 0, (0, 0, 0), "QS_RX_UNHANDLED"),  # a global frame
    (s.MAV_FRAME_LOCAL_NED, 0xFFF & ~s.POS_FORCE_SET, (0, 0, 0), "QS_RX_UNHANDLED"),
    (s.MAV_FRAME_LOCAL_NED, 0, (math.nan, 0, 0), "QS_RX_RANGE"),
    (s.MAV_FRAME_LOCAL_NED, 0, (1e7, 0, 0), "QS_RX_RANGE"),
    (s.MAV_FRAME_LOCAL_NED, s.POS_Y_IGNORE | s.POS_IGNORE_VELOCITY | s.POS_IGNORE_ACCELERATION,
     (1, 0, 0), "QS_RX_UNHANDLED"),
])
def test_bad_position_setpoints_are_refused(frame, mask, pos, counter):
    with pytest.raises(s.SetpointError) as e:
        s.position_target_to_paper(frame, mask, pos, (0, 0, 0), (0, 0, 0), 0.0, 0.0, 0.0,
                                   (0.0, 0.0, 0.0))
    assert e.value.counter == counter


def test_yaw_maps():
    for psi in np.linspace(-3.1, 3.1, 13):
        assert s.yaw_ned_to_paper(s.yaw_paper_to_ned(psi)) == pytest.approx(psi, abs=1e-12)
