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
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import can

VCAN_CHANNEL = os.environ.get("OTSM_VCAN_CHANNEL", "vcan0")
VIRTUAL = "virtual"
SOCKETCAN = "socketcan"
KINDS = (VIRTUAL, SOCKETCAN)
#: Liveness guard for a frame that must come (an echo, a frame already sent); never a limit on
#: how fast it comes.
FRAME_GUARD_S = 5.0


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

    def sender(self, ids: Iterable[int]) -> Sender:
        """A node that sends the standard ids *ids*; see :class:`Sender`."""
        return Sender(self, ids)


class Sender:
    """A test's transmitting node: ``send`` returns once every unfiltered bus holds the frame.

    Why: a component that drains its bus without blocking (the emulator's ``recv(timeout=0)``
    each tick) must find a frame the test sent before that tick, on both transports, whatever
    the machine's speed. python-can's virtual bus delivers inside ``send``. SocketCAN delivers
    in the kernel's receive softirq, which may run later (in ksoftirqd); so here this socket
    receives its own frames (``receive_own_messages``, kernel-filtered to *ids*: nobody else
    sends them) and ``send`` waits for the echo. For each frame the kernel serves the unfiltered
    sockets before the filtered ones (``can_rcv_filter``, net/can/af_can.c), so once the echo
    is here every socket opened without filters (the component's) has the frame as well.
    """

    def __init__(self, transport: Transport, ids: Iterable[int]) -> None:
        self.ids = frozenset(ids)
        self.echo = transport.kind == SOCKETCAN
        self.bus = transport.bus(
            receive_own_messages=self.echo,
            can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False}
                         for i in sorted(self.ids)])

    def __enter__(self) -> Sender:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    def shutdown(self) -> None:
        self.bus.shutdown()

    def send(self, msg: can.Message) -> None:
        """Send *msg* (a standard id of ``ids``); on socketcan, return after its echo."""
        assert not msg.is_extended_id and msg.arbitration_id in self.ids, msg
        self.bus.send(msg)
        if not self.echo:
            return
        echo = self.bus.recv(FRAME_GUARD_S)
        assert echo is not None, f"no echo of {msg} within {FRAME_GUARD_S} s"
        assert (echo.arbitration_id, bytes(echo.data)) == (msg.arbitration_id, bytes(msg.data))
