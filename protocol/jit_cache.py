"""numba's on-disk cache, keyed by the source of the kernels it holds.

numba invalidates a cached kernel only when the file that defines it changes. A kernel
that calls a jitted function of another module carries that callee's machine code, and
keeps the old code after the callee's module changed: after a ``git pull`` or an edit, a
stale ``__pycache__`` runs yesterday's controller without a word (seen on 2026-12-21: the
swarm's ``aircraft_command`` ran the previous stage 2 after the stage-2 modules changed,
until its cache was deleted). Module globals read by kernels (array layouts,
constants) are frozen into them the same way.

:func:`pin_numba_cache` therefore points ``NUMBA_CACHE_DIR`` at a directory named by a hash
of every module of ours that defines a kernel and of every module of ours those import
(transitively): any change to code a kernel can see starts a fresh cache, and editing the
rest (the command line, the service) does not. A ``NUMBA_CACHE_DIR`` already set (the
container image warms its own) is left as it is. The packages' ``__init__`` call it before
any kernel is decorated; child processes inherit the variable.
"""

from __future__ import annotations

import hashlib
import os
import re
import sys
from pathlib import Path

ENV = "NUMBA_CACHE_DIR"
PACKAGES = ("protocol", "sitl", "ground")
#: what a module that defines a kernel contains (the seeds of the closure)
_KERNEL_MARKS = (b"njit", b"@jit", b"vectorize", b"cfunc")
_FROM = re.compile(r"from\s+((?:protocol|sitl|ground)(?:\.\w+)*)\s+import\s+\(?([\w\s,]*)")
_PLAIN = re.compile(r"import\s+((?:protocol|sitl|ground)(?:\.\w+)*)")


def _module_names(root: Path, files) -> dict[str, Path]:
    """Dotted module name -> file, for our modules under ``root``."""
    out = {}
    for f in files:
        parts = f.relative_to(root).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = f
    return out


def _imports(modules: dict[str, Path], text: str) -> set[Path]:
    """The files of our modules that ``text`` imports (``from a.b import c``: a/b and, when
    it is a module, a/b/c; a parenthesised list is read to its line's end)."""
    out = set()
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("from "):
            m = _FROM.match(line)
            if m is None:
                continue
            base = m.group(1)
            names = [base] + [f"{base}.{n.split()[0]}" for n in m.group(2).split(",")
                              if n.strip()]
        elif line.startswith("import "):
            m = _PLAIN.match(line)
            if m is None:
                continue
            names = [m.group(1)]
        else:
            continue
        for name in names:
            f = modules.get(name)
            if f is not None:
                out.add(f)
    return out


def source_key(root: Path) -> str:
    """The hash of the modules under ``root`` (a directory holding our packages) that a
    kernel can see: those that define kernels and, transitively, what they import."""
    texts = {p: p.read_bytes() for pkg in PACKAGES for p in sorted((root / pkg).rglob("*.py"))}
    modules = _module_names(root, texts)
    todo = [p for p, t in texts.items() if any(k in t for k in _KERNEL_MARKS)]
    seen: set[Path] = set()
    while todo:
        p = todo.pop()
        if p in seen or p not in texts:
            continue
        seen.add(p)
        todo.extend(_imports(modules, texts[p].decode("utf-8", "replace")))
    h = hashlib.sha256()
    for p in sorted(seen):
        h.update(p.relative_to(root).as_posix().encode() + b"\0" + texts[p] + b"\0")
    return h.hexdigest()[:20]


def cache_home() -> Path:
    """Where the keyed caches live: ``$XDG_CACHE_HOME/quadswarm/numba`` (``~/.cache``)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "quadswarm" / "numba"


def pin_numba_cache() -> str | None:
    """Set ``NUMBA_CACHE_DIR`` to this source's cache (module docstring) unless it is set;
    the directory chosen, or None when it was left alone."""
    if os.environ.get(ENV):
        return None
    root = Path(__file__).resolve().parent.parent
    try:
        d = str(cache_home() / source_key(root))
    except OSError:  # an unreadable tree or no home: numba's own cache then
        return None
    os.environ[ENV] = d
    config = sys.modules.get("numba.core.config")
    if config is not None:  # numba came first: it read the environment already
        config.CACHE_DIR = d
    return d


__all__ = ["ENV", "cache_home", "pin_numba_cache", "source_key"]
