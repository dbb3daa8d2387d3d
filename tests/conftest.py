"""Shared fixtures. vcan tests: skipped locally without vcan0, but a *failure* under CI=true."""

from __future__ import annotations

import os
import socket

import pytest

VCAN_CHANNEL = os.environ.get("OTSM_VCAN_CHANNEL", "vcan0")


def vcan_available(channel: str = VCAN_CHANNEL) -> str | None:
    """Return None if a SocketCAN socket can be bound to *channel*, else the reason why not."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"AF_CAN socket failed ({exc}); the kernel has no CAN support"
    try:
        s.bind((channel,))
    except OSError as exc:
        return f"cannot bind {channel} ({exc}); run `otsm-vcan up` or use tools/uml_run.py"
    finally:
        s.close()
    return None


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
