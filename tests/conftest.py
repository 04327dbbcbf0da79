"""Test markers that follow from what a test uses.

``system``: every test that starts an airframe process through the pytest plugin's
fixtures (``airframe_factory``, ``airframe``, ``mav_client``) is a system test; other
system and slow tests carry their markers in their modules. The developer loop is
``python -m pytest -q -m "not slow and not system"``.
"""

from __future__ import annotations

import pytest

_PROCESS_FIXTURES = {"airframe_factory", "airframe", "mav_client"}


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if _PROCESS_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.system)
