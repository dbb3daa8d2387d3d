"""Shared fixtures and hooks. vcan tests: skipped locally without vcan0, a *failure* under CI=true.

Plain helpers live in ``tests/support`` (tests import those, never this file).
"""

from __future__ import annotations

import logging
import os

import pytest
from support.transport import SOCKETCAN, VCAN_CHANNEL, VIRTUAL, Transport


def vcan_available(channel: str = VCAN_CHANNEL) -> str | None:
    """None if a SocketCAN socket binds to *channel* (link up), else why not: the same probe
    otsm-vcan, the bench and tools/run-tests use."""
    from otsm_tools.testbed.vcan import vcan_reason

    return vcan_reason(channel)


_VCAN_REASON: list[str | None] = []


def pytest_runtest_setup(item):
    """vcan tests need vcan0. Without it: skip locally, fail under CI=true (a skip is no pass)."""
    if item.get_closest_marker("vcan") is None:
        return
    if not _VCAN_REASON:
        _VCAN_REASON.append(vcan_available())
    reason = _VCAN_REASON[0]
    if reason is None:
        return
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(f"CI=true and this vcan test cannot run: {reason}", pytrace=False)
    pytest.skip(f"no vcan: {reason}")


@pytest.fixture(params=[VIRTUAL, pytest.param(SOCKETCAN, marks=pytest.mark.vcan)])
def transport(request: pytest.FixtureRequest) -> Transport:
    """The bus a component test runs over, once per transport: a virtual channel of its own,
    and the vcan channel (marked ``vcan``: ``-m vcan`` runs only that one, ``-m "not vcan"``
    only the virtual one). A test that only makes sense on one of them narrows it with
    ``@pytest.mark.parametrize("transport", [VIRTUAL], indirect=True)``."""
    return Transport.of(request.param)


@pytest.fixture(autouse=True)
def _restore_logging():
    """A daemon's main() installs its log handler on the root logger; do not leak it into other tests."""
    root = logging.getLogger()
    before, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        if h not in before:
            root.removeHandler(h)
    root.setLevel(level)
