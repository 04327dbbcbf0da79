"""protocol.link.MavlinkLink at the packet level: real UDP sockets on 127.0.0.1."""

from __future__ import annotations

import math
import os
import select
import time

import pytest

from protocol.framing import odometry_payload
from protocol.link import MavlinkLink, udp_socket
from protocol.mavlink import M
from protocol.signing import signing_timestamp

_ODO_ID = M.MAVLINK_MSG_ID_ODOMETRY
_ODO_EXTRA = M.MAVLink_odometry_message.crc_extra
_CONV = ((1.0, 2.0, -3.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.1, 0.2, 0.3),
         (0.0, 0.0, 0.0))


def _link(key: bytes | None = None, sysid: int = 1, **kw) -> MavlinkLink:
    return MavlinkLink(udp_socket("127.0.0.1", 0), sysid, 1, key=key, **kw)


def _addr(link: MavlinkLink) -> tuple[str, int]:
    return link.sock.getsockname()


def _heartbeat(link: MavlinkLink) -> bytes:
    return link.pack(link.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                               0))


def _datagrams(link: MavlinkLink, n: int, timeout: float = 2.0) -> list[tuple[bytes, tuple]]:
    out = []
    end = time.monotonic() + timeout
    while len(out) < n and (left := end - time.monotonic()) > 0:
        select.select([link.sock], [], [], left)
        while (got := link.recv()) is not None:
            out.append(got)
    return out


@pytest.fixture
def links():
    made: list[MavlinkLink] = []

    def make(*args, **kw) -> MavlinkLink:
        link = _link(*args, **kw)
        made.append(link)
        return link

    yield make
    for link in made:
        link.close()


def test_sequence_numbers_take_one_rule_and_wrap(links):
    a, b = links(), links(sysid=255)
    a.set_default_peer(_addr(b))
    for i in range(600):  # pymavlink messages and framed payloads share the counter
        if i % 3:
            a.send(a.mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, 0, 0, 0, 0))
        else:
            a.send_payload(_ODO_ID, _ODO_EXTRA, odometry_payload(i, _CONV))
    got = _datagrams(b, 600)
    seqs = [f.data[4] for data, _ in got for f in b.frames(data)]
    assert seqs == [i % 256 for i in range(600)]
    assert a.tx_frames == 600 and a.tx_errors == 0
    m = b.decode(next(b.frames(got[3][0])))
    assert m.get_type() == "ODOMETRY" and m.time_usec == 3 and m.get_seq() == 3


def test_peers_learned_capped_expire_and_the_default_peer_stays(links):
    vehicle = links(max_peers=3, peer_expiry_s=0.5)
    default = links(sysid=255)
    vehicle.set_default_peer(_addr(default))
    gcs = [links(sysid=200 + i) for i in range(4)]
    now = time.monotonic()
    for i, g in enumerate(gcs):  # each writes a valid frame: learned as a peer
        g.send_to(_heartbeat(g), _addr(vehicle))
        (data, addr), = _datagrams(vehicle, 1)
        assert list(vehicle.frames(data))
        vehicle.add_peer(addr, now + i)
    # capped at 3: the default peer and the two newest learned ones (the oldest gave way)
    assert set(vehicle.peer_list) == {_addr(default), _addr(gcs[2]), _addr(gcs[3])}
    vehicle.send(vehicle.mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, 0, 0, 0, 0))
    for peer in (default, gcs[2], gcs[3]):
        assert len(_datagrams(peer, 1)) == 1
    assert _datagrams(gcs[0], 1, timeout=0.2) == []
    # a peer that speaks again is refreshed; silence expires the learned ones only
    vehicle.add_peer(_addr(gcs[3]), now + 10.0)
    vehicle.expire_peers(now + 3 + 0.6)
    assert set(vehicle.peer_list) == {_addr(default), _addr(gcs[3])}
    vehicle.expire_peers(now + 1e9)
    assert vehicle.peer_list == [_addr(default)] and vehicle.peers[_addr(default)] == math.inf
    # the default peer is never the one to give way, and is not re-timed by its frames
    vehicle.add_peer(_addr(default), now + 20.0)
    assert vehicle.peers[_addr(default)] == math.inf


def test_default_peer_host_name_is_looked_up(links):
    a, b = links(), links()
    a.resolve_in_background("localhost", _addr(b)[1], first_wait_s=5.0)
    assert a.unresolved is None and a.default_peer == ("127.0.0.1", _addr(b)[1])


def test_wrong_key_and_unsigned_frames_are_refused_and_counted(links):
    key = os.urandom(32)
    refused: list[str] = []
    vehicle = links(key, on_refused=refused.append)
    genuine, wrong, unsigned = links(key, sysid=255), links(os.urandom(32), sysid=254), links()
    for sender in (genuine, wrong, unsigned, wrong):
        sender.send_to(_heartbeat(sender), _addr(vehicle))
    got = _datagrams(vehicle, 4)
    accepted = [f for data, _ in got for f in vehicle.frames(data)]
    assert [f.sysid for f in accepted] == [255]
    assert vehicle.decode(accepted[0]).get_signed()
    assert vehicle.rx_refused == {"badsig": 2, "unsigned": 1}
    assert sorted(refused) == ["badsig", "badsig", "unsigned"]


def test_forged_future_timestamp_does_not_lock_out_the_genuine_stream(links):
    key = os.urandom(32)
    vehicle, ground = links(key), links(key, sysid=255)
    frames = [_heartbeat(ground) for _ in range(3)]
    forged = bytearray(frames[0])  # the genuine stream's ids, a timestamp far ahead
    forged[-12:-6] = (signing_timestamp() + 10**9).to_bytes(6, "little")
    for buf in (bytes(forged), frames[0], frames[1], frames[1], frames[2]):
        ground.send_to(buf, _addr(vehicle))
    got = _datagrams(vehicle, 5)
    accepted = [f.data for data, _ in got for f in vehicle.frames(data)]
    assert accepted == frames  # the forgery changed nothing; the replay was refused
    assert vehicle.rx_refused == {"badsig": 1, "replay": 1}
    # a correctly signed frame of a new stream that is over a minute old is a replay too
    old = links(key, sysid=9)
    old.mav.signing.timestamp = signing_timestamp() - 10**7
    buf = old.mav.heartbeat_encode(M.MAV_TYPE_GCS, 0, 0, 0, 0).pack(old.mav)
    old.send_to(buf, _addr(vehicle))
    (data, _), = _datagrams(vehicle, 1)
    assert list(vehicle.frames(data)) == [] and vehicle.rx_refused["replay"] == 2


def test_junk_is_counted_by_kind(links):
    a, b = links(), links()
    good = _heartbeat(b)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    b.send_to(b"\x01\x02\x03" + good + bytes(bad_crc) + good[:7], _addr(a))
    (data, _), = _datagrams(a, 1)
    assert len(list(a.frames(data))) == 1
    assert {"garbage", "crc", "truncated"} <= set(a.rx_refused)
    assert set(a.rx_refused) <= {"garbage", "crc", "truncated"}


def test_send_errors_are_counted_not_raised(links):
    a = links()
    a.set_default_peer(("127.0.0.1", 9))
    a.sock.close()  # a closed socket: every send fails
    a.send(a.mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, 0, 0, 0, 0))
    assert a.tx_errors == 1 and a.tx_frames == 0


def test_reply_reaches_the_asker_once_and_pack_errors_are_counted(links):
    errors: list[Exception] = []
    a = links(on_tx_error=errors.append)
    ground, asker = links(sysid=255), links(sysid=254)
    a.set_default_peer(_addr(ground))
    a.reply(a.mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, 0, 0, 0, 0), _addr(asker))
    assert len(_datagrams(ground, 1)) == 1 and len(_datagrams(asker, 1)) == 1
    a.reply(a.mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, 0, 0, 0, 0), _addr(ground))
    assert len(_datagrams(ground, 2, 0.3)) == 1  # the asker is a peer: not twice
    a.send(a.mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, 0, 0, 0, 0))
    assert len(_datagrams(ground, 1)) == 1
    assert _datagrams(asker, 1, 0.3) == []  # a reply made nobody a peer
    seq = a.mav.seq
    # a float32 overflow and an integer out of its field: counted, nothing sent, no raise
    a.send(M.MAVLink_odometry_message(0, 0, 0, 1e300, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                                      [math.nan] * 21, [math.nan] * 21, 0, 0, 0))
    a.reply(M.MAVLink_global_position_int_message(0, 2**40, 0, 0, 0, 0, 0, 0, 0), _addr(asker))
    assert a.tx_pack_errors == 2 and len(errors) == 2 and a.mav.seq == seq
    assert _datagrams(ground, 1, 0.3) == [] and _datagrams(asker, 1, 0.3) == []
