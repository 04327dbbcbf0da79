"""The README's main command on a fresh install: numba's cache is empty.

Every airframe process used to compile the physics and the autopilot itself (~30 s of CPU
each, six at once on two cores) while the ground's 60 s start-up timeout ran: the first
``quadswarm run`` after an install timed out. The launcher now compiles once before it
starts anything (``ground.ops.warm``); the children only load the cache.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow


def test_the_first_run_after_an_install_compiles_once_and_flies(tmp_path):
    env = dict(os.environ)
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "numba-cache")  # empty: a fresh install
    env["NUMBA_DEBUG_CACHE"] = "1"  # numba prints each kernel it compiles and saves
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "ground.cli", "run", "--scenario", "paper",
                        "--duration", "1", "--out", str(out)], env=env, capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-4000:]
    assert "compiling the numba kernels" in p.stderr and "kernels compiled in" in p.stderr
    assert "data saved" in p.stdout  # the launcher compiled: the cache was empty
    logs = sorted((out / "logs").glob("airframe-*.log"))
    assert len(logs) == 6
    for log in logs:
        text = log.read_text()
        assert "data loaded" in text, text[-2000:]  # numba's debug output reached the log
        compiled = [ln for ln in text.splitlines() if "data saved" in ln]
        assert not compiled, f"{log.name} compiled kernels itself: {compiled[:5]}"
    # the ground's controller passes came from the cache too (records may compile theirs)
    ground = (out / "logs" / "ground.out").read_text()
    batch = [ln for ln in ground.splitlines() if "data saved" in ln and "batch" in ln]
    assert not batch, batch
