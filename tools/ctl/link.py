"""The thin transport half of ``otsm-ctl``: open the bus, pump frames into a view, send.

Bus resolution is :func:`otsm_rt.bus.resolve_bus` / :func:`otsm_rt.bus.open_bus`, the same as
the controller, the emulator and otsm-trace: ``--interface/--channel`` > ``CAN_INTERFACE`` /
``CAN_CHANNEL`` > the ``bus:`` section of ``--config`` > python-can's own configuration.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import can

from otsm_rt.bus import open_bus, resolve_bus
from otsm_rt.codec import ID_MASK, MsgType
from otsm_tools.ctl.axis import BusView

__all__ = ["ENV_STATE_DIR", "CounterStore", "Link", "type_filters"]

#: Where the alive counters of the last run are kept (default: $XDG_RUNTIME_DIR/otsm-ctl).
ENV_STATE_DIR = "OTSM_CTL_STATE_DIR"
POLL_S = 0.05  # longest single recv: Ctrl-C and deadlines are seen this soon


def type_filters(types: Iterable[MsgType], node: int | None = None) -> list[dict[str, Any]]:
    """python-can filters passing these message types (of one node, or of every node)."""
    mask = ID_MASK if node is not None else 0x1F
    base = (node << 5) if node is not None else 0
    return [{"can_id": base | int(t), "can_mask": mask, "extended": False}
            for t in dict.fromkeys(types)]


class Link:
    """One open bus and where it came from (for messages that name node and channel)."""

    def __init__(self, bus: can.BusABC, interface: Any, channel: Any) -> None:
        self.bus = bus
        self.interface = interface
        self.channel = channel

    @classmethod
    def open(cls, bus_cfg: Any, interface: str | None, channel: str | None,
             filters: list[dict[str, Any]] | None) -> Link:
        """Raises :class:`otsm_rt.bus.BusOpenError` naming interface, channel and cause."""
        spec = resolve_bus(bus_cfg, interface, channel)
        kwargs: dict[str, Any] = {"can_filters": filters} if filters else {}
        bus = open_bus(bus_cfg, interface, channel, **kwargs)
        return cls(bus, spec.interface or type(bus).__name__, spec.channel)

    @property
    def description(self) -> str:
        return f"{self.interface} {self.channel}"

    def pump(self, view: BusView, seconds: float,
             until: Callable[[], bool] | None = None,
             on_frame: Callable[[Any, Any], None] | None = None) -> bool:
        """Feed frames into *view* for *seconds* or until ``until()``; True when it came true.

        *on_frame(axis, frame)* sees each decoded frame as it arrives.
        """
        end = time.monotonic() + seconds
        if until is not None and until():
            return True
        while (left := end - time.monotonic()) > 0:
            msg = self.bus.recv(min(left, POLL_S))
            if msg is not None:
                got = view.feed(msg, msg.timestamp or time.time())
                if got is not None and on_frame is not None:
                    on_frame(*got)
            if until is not None and until():
                return True
        return until is not None and until()

    def send(self, msgs: Sequence[can.Message]) -> float:
        """Send in order; returns the wall time just before the first one went out."""
        t = time.time()
        for m in msgs:
            self.bus.send(m)
        return t

    def close(self) -> None:
        self.bus.shutdown()


class CounterStore:
    """The alive counters this tool will use next, per channel and node, kept between runs.

    Best effort: a missing or unreadable file means counter 0, a write that fails is skipped.
    Wrong counters cost one rejected frame in the controller, never a lost command (the pair
    scheme in :mod:`otsm_tools.ctl.axis`).
    """

    def __init__(self, path: Path | None = None) -> None:
        self.path = path if path is not None else self.default_path()

    @staticmethod
    def default_path() -> Path:
        d = os.environ.get(ENV_STATE_DIR)
        if not d:
            run = os.environ.get("XDG_RUNTIME_DIR")
            d = (str(Path(run) / "otsm-ctl") if run
                 else str(Path(tempfile.gettempdir()) / f"otsm-ctl-{os.getuid()}"))
        return Path(d) / "counters.json"

    @staticmethod
    def key(channel: Any, node: int) -> str:
        return f"{channel}/{node}"

    def _read(self) -> dict[str, Any]:
        try:
            data = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return {}
        return data if isinstance(data, dict) else {}

    def load(self, channel: Any, node: int) -> dict[str, int]:
        got = self._read().get(self.key(channel, node))
        out = {"control": 0, "setpoint": 0}
        if isinstance(got, dict):
            for k in out:
                v = got.get(k)
                if isinstance(v, int) and 0 <= v <= 15:
                    out[k] = v
        return out

    def save(self, channel: Any, node: int, counters: dict[str, int]) -> None:
        data = self._read()
        data[self.key(channel, node)] = dict(counters)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(json.dumps(data, sort_keys=True))
            os.replace(tmp, self.path)
        except OSError:
            pass
