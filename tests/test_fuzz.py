"""``quadswarm fuzz``: fuzzed frames at a live airframe and a live ground agent (CI: 10^5)."""

from __future__ import annotations

import os

import pytest

from ground.bench.fuzz import fuzz, fuzz_airframe
from ground.bench.fuzz_frames import KINDS, FrameFuzzer
from protocol.framing import Frame, scan_frames
from protocol.signing import verify_signature

CI_FRAMES = 100_000


@pytest.mark.parametrize("target", ["airframe", "ground"])
def test_no_fuzzed_frame_carries_a_fresh_genuine_signature(target):
    """The generator itself never sends a genuine signed frame unaltered (only replays)."""
    key = os.urandom(32)
    f = FrameFuzzer(target, genuine_sysid=255 if target == "airframe" else 1,
                    genuine_compid=190 if target == "airframe" else 1, target_sysid=1,
                    key=key, seed=4)
    replayed = {bytes(b) for b in f.replayable}
    valid_sig = 0
    for _ in range(20_000):
        for part in scan_frames(f.datagram()):
            if isinstance(part, Frame) and part.signed and verify_signature(key, part.data):
                # only far-future/backdated timestamps keep a hash... which then fails
                valid_sig += part.data not in replayed
    assert valid_sig == 0
    assert set(f.counts) == set(KINDS) and min(f.counts.values()) > 1000


def test_unsigned_fuzzing_leaves_out_the_signing_kinds():
    f = FrameFuzzer("airframe", genuine_sysid=255, genuine_compid=190, target_sysid=1,
                    key=None, seed=1)
    for _ in range(2000):
        f.datagram()
    assert "wrongkey" not in f.counts and f.counts["valid"] > 0


@pytest.mark.system
def test_fuzz_ci_run_no_crash_no_forgery_state_unchanged(tmp_path):
    report = fuzz(CI_FRAMES, target="both", signed=True, seed=15)
    rows = {r["target"]: r for r in report["targets"]}
    assert report["frames_sent"] >= CI_FRAMES
    for r in rows.values():
        assert r["crashes"] == 0, r
        assert r["accepted_forgeries"] == 0, r
        assert r["state_unchanged"], r
    a, g = rows["airframe"], rows["ground"]
    assert a["telemetry_equal"] and a["telemetry_messages"] > 600 and not a["params_changed"]
    counters = a["airframe_counters"]
    for name in ("QS_RX_GARBAGE", "QS_RX_CRC", "QS_RX_UNSIGNED", "QS_RX_BADSIG",
                 "QS_RX_REPLAY"):
        assert counters.get(name, 0) > 0, name  # the frames did arrive and were refused
    assert g["runs"] >= 1 and g["runs_differing"] == 0 and g["refused_by_ground"] > 0


@pytest.mark.system
def test_fuzz_detects_a_leaked_genuine_frame():
    """The checker can fail: one correctly signed PARAM_SET from an attacker socket is an
    accepted forgery and changes the state."""
    r = fuzz_airframe(2_000, signed=True, seed=2, steps=100, leak_genuine=True)
    assert r["accepted_forgeries"] >= 1
    assert not r["state_unchanged"] and "QS_MASS" in r["params_changed"]
