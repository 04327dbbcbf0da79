"""The layer contracts of pyproject.toml ([tool.importlinter]) hold, and they can fail."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LINT = [sys.executable, "-c", "import sys; from importlinter.cli import lint_imports_command; "
        "sys.exit(lint_imports_command())", "--no-cache"]


def _lint(root: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run(LINT, cwd=root, env=env, capture_output=True, text=True, timeout=120)


def test_the_layer_contracts_hold():
    r = _lint(REPO)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "4 kept, 0 broken" in r.stdout


def test_a_sitl_to_ground_import_breaks_the_contracts(tmp_path):
    """A function-local import of the ground from the vehicle (what the old airframe CLI
    did) is found: grimp sees imports inside functions."""
    for pkg in ("protocol", "sitl", "ground"):
        shutil.copytree(REPO / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    state = tmp_path / "sitl" / "model" / "state.py"
    state.write_text(state.read_text() + "\n\ndef _bad():\n    import ground.cli  # noqa\n")
    r = _lint(tmp_path)
    assert r.returncode != 0
    assert "sitl is not allowed to import ground" in r.stdout
    assert "sitl.model.state -> ground.cli" in r.stdout
