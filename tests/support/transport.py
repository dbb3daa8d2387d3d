"""How a test reaches a CAN bus: python-can's in-process ``virtual`` bus or SocketCAN (vcan).

Why one module: the vcan channel (``OTSM_VCAN_CHANNEL``, default ``vcan0``) is read here and
nowhere else, and a suite that runs a component over a bus runs each test on both transports
through one object, :class:`Transport` (the ``transport`` fixture in ``tests/conftest.py``
yields it): a virtual channel of its own per test (python-can's virtual bus lives in this
process, so two tests sharing a channel name would see each other's frames), or the vcan
channel, which the whole guest shares.
"""

from __future__ import annotations

import os
import uuid
from dataclasses import dataclass
from typing import Any

import can

VCAN_CHANNEL = os.environ.get("OTSM_VCAN_CHANNEL", "vcan0")
VIRTUAL = "virtual"
SOCKETCAN = "socketcan"
KINDS = (VIRTUAL, SOCKETCAN)


def virtual_channel() -> str:
    """A python-can virtual channel name no other test uses."""
    return f"otsm-test-{uuid.uuid4().hex[:8]}"


@dataclass(frozen=True)
class Transport:
    """One bus for one test: the python-can interface (``kind``) and its channel."""

    kind: str
    channel: str

    @classmethod
    def of(cls, kind: str) -> Transport:
        """A fresh virtual channel, or the vcan channel."""
        if kind == VIRTUAL:
            return cls(VIRTUAL, virtual_channel())
        if kind == SOCKETCAN:
            return cls(SOCKETCAN, VCAN_CHANNEL)
        raise ValueError(f"unknown transport {kind!r}; one of {KINDS}")

    @property
    def crosses_processes(self) -> bool:
        """Whether another process can join the bus (python-can's virtual bus cannot)."""
        return self.kind == SOCKETCAN

    def bus(self, **kwargs: Any) -> can.BusABC:
        """A python-can bus on this transport (*kwargs*: filters, receive_own_messages...)."""
        return can.Bus(interface=self.kind, channel=self.channel, **kwargs)
