"""The docs that are declared in code stay the code's: the parameter table of
docs/protocol.md is rendered from protocol.params.PARAMS.

Regenerate after changing the table: ``python tests/test_docs.py --write``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from protocol.params import PARAMS, ParamDef

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"
BEGIN = "<!-- parameters: generated from protocol/params.py by tests/test_docs.py -->"
END = "<!-- end of parameters -->"


def _number(x: float) -> str:
    return f"{x:g}" if math.isfinite(x) else ("inf" if x > 0 else "-inf")


def _row(p: ParamDef) -> str:
    if not p.writable:
        access, rng = "no", ""
    else:
        access = "before start" if p.name in ("QS_CTRL_RATE", "QS_PHYS_RATE") else "yes"
        rng = p.range_text()
    default = _number(p.default) if p.writable or p.default else ""
    doc = p.doc.replace("|", "\\|")
    return f"| `{p.name}` | {p.kind} | {p.unit} | {access} | {rng} | {default} | {doc} |"


def render() -> str:
    """The markdown table of every parameter, in the table's order."""
    head = ("| name | type | unit | writable | range | default | meaning |\n"
            "|---|---|---|---|---|---|---|")
    return "\n".join([BEGIN, head, *(_row(p) for p in PARAMS), END])


def _split(text: str) -> tuple[str, str, str]:
    i, j = text.index(BEGIN), text.index(END) + len(END)
    return text[:i], text[i:j], text[j:]


def test_protocol_md_parameter_table_is_the_codes():
    _, table, _ = _split(DOC.read_text())
    assert table == render(), "run: python tests/test_docs.py --write"


def test_every_parameter_is_in_the_rendered_table():
    table = render()
    for p in PARAMS:
        assert f"| `{p.name}` |" in table


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    before, _, after = _split(DOC.read_text())
    DOC.write_text(before + render() + after)
    print(f"wrote {DOC}")
