"""The null chain of ``quadswarm bench run`` (ground.bench.chain): real processes and
loopback sockets, a step's datagrams and nothing else."""

import math

import pytest

from ground.bench.chain import null_chain


@pytest.mark.parametrize("spin", [True, False])
def test_null_chain_answers_every_socket_of_every_process(spin):
    r = null_chain(5, per_process=2, steps=40, spin=spin, warm=5)
    assert (r["sockets"], r["processes"], r["steps"], r["spin"]) == (5, 3, 40, spin)
    assert 0 < r["median_us"] < 1e6 and math.isfinite(r["mean_us"])
    assert r["real_time_factor_at_250_hz"] == pytest.approx(4000.0 / r["mean_us"])


def test_null_chain_refuses_an_empty_chain():
    with pytest.raises(ValueError, match="at least 1"):
        null_chain(0)
    with pytest.raises(ValueError, match="at least 1"):
        null_chain(3, per_process=0)
