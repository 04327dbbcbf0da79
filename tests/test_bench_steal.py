"""The benches' CPU steal figure (ground.bench.steal): the share of the machine's CPU time
between two readings of /proc/stat that the hypervisor gave to other guests."""

from __future__ import annotations

import math
import sys

import pytest

from ground.bench.steal import cpu_times, steal_percent


def test_steal_is_the_share_of_the_counted_time():
    # user nice system idle iowait irq softirq steal guest guest_nice
    before = [100, 0, 50, 800, 0, 0, 0, 50, 10, 0]
    after = [200, 0, 100, 1400, 0, 0, 0, 250, 30, 0]  # +950 in all, 200 of it stolen
    assert steal_percent(before, after) == pytest.approx(100.0 * 200 / 950)
    assert steal_percent(before, before) != steal_percent(before, before)  # NaN: no time
    assert math.isnan(steal_percent(None, after)) and math.isnan(steal_percent([1, 2], [3, 4]))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/stat is Linux's")
def test_this_machine_counts_cpu_time():
    a = cpu_times()
    assert a is not None and len(a) >= 8 and all(x >= 0 for x in a)
    b = cpu_times()
    assert 0.0 <= steal_percent(a, [x + 1 for x in b]) <= 100.0
