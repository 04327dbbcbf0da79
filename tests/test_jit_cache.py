"""numba's cache keyed by the source its kernels can see (protocol.jit_cache)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from protocol import jit_cache

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    """A copy of our three packages, without their caches."""
    for pkg in jit_cache.PACKAGES:
        shutil.copytree(REPO / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path


def _append(path: Path, text: str) -> None:
    path.write_text(path.read_text() + text)


def test_the_key_follows_the_kernels_and_what_they_import_only(tree: Path) -> None:
    k0 = jit_cache.source_key(tree)
    assert jit_cache.source_key(tree) == k0  # deterministic
    assert k0 == jit_cache.source_key(REPO)  # the copy holds the same source

    cli = tree / "ground" / "cli.py"  # no kernel sees the command line
    old = cli.read_text()
    _append(cli, "\n# an edit no kernel can see\n")
    assert jit_cache.source_key(tree) == k0
    cli.write_text(old)

    dyn = tree / "sitl" / "model" / "dynamics.py"  # defines kernels
    old = dyn.read_text()
    _append(dyn, "\n# a kernel module changed\n")
    assert jit_cache.source_key(tree) != k0
    dyn.write_text(old)
    assert jit_cache.source_key(tree) == k0

    # no kernel of its own, but its layout constants are frozen into the kernels
    state = tree / "sitl" / "model" / "state.py"
    assert not any(m in state.read_bytes() for m in jit_cache._KERNEL_MARKS)
    _append(state, "\n# a constant a kernel reads\n")
    assert jit_cache.source_key(tree) != k0


def test_a_deployments_cache_directory_is_left_alone(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.setenv(jit_cache.ENV, str(tmp_path / "mine"))
    assert jit_cache.pin_numba_cache() is None
    assert os.environ[jit_cache.ENV] == str(tmp_path / "mine")


def _child_env(tree: Path, cache_home: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != jit_cache.ENV}
    env.update(PYTHONPATH=str(tree), XDG_CACHE_HOME=str(cache_home))
    return env


def test_a_changed_callee_is_compiled_again_not_read_from_a_stale_cache(
        tree: Path, tmp_path: Path) -> None:
    """Kernel ``outer`` (its own module) inlines kernel ``inner`` of another module. numba
    keys a cached kernel by its own file only; the keyed directory makes a change of
    ``inner`` reach ``outer``."""
    model = tree / "sitl" / "model"
    (model / "probe_inner.py").write_text(
        "from numba import njit\n\n\n@njit(cache=True)\ndef inner():\n    return 1.0\n")
    (model / "probe_outer.py").write_text(
        "from numba import njit\n\nfrom sitl.model.probe_inner import inner\n\n\n"
        "@njit(cache=True)\ndef outer():\n    return inner() + 10.0\n")
    home = tmp_path / "cache-home"
    code = ("import os, sitl\nimport numba\nfrom sitl.model.probe_outer import outer\n"
            "print(outer(), os.environ['NUMBA_CACHE_DIR'], numba.config.CACHE_DIR)\n")

    def run() -> tuple[float, str, str]:
        out = subprocess.run([sys.executable, "-c", code], cwd=tree, env=_child_env(tree, home),
                             capture_output=True, text=True, timeout=120, check=True)
        value, env_dir, numba_dir = out.stdout.split()
        return float(value), env_dir, numba_dir

    v1, d1, n1 = run()
    assert v1 == 11.0
    assert d1 == n1 == str(home / "quadswarm" / "numba" / jit_cache.source_key(tree))
    assert any(Path(d1).rglob("*.nbi")), "outer was not cached"
    assert run()[0] == 11.0  # from the cache

    (model / "probe_inner.py").write_text(
        "from numba import njit\n\n\n@njit(cache=True)\ndef inner():\n    return 2.0\n")
    v2, d2, _ = run()
    assert v2 == 12.0
    assert d2 != d1
