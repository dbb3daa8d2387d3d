"""What the controller and the plant configs share: the axis defaults, the bus, the RT setup.

The reference axis (``mass``, ``force_bound``, ``period_s``) is defined once here, so the
controller and the plant a scenario pairs by default describe the same axis.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from otsm_rt.codec import NODE_MAX
from otsm_rt.rt import GC_MODES

from .fields import (
    FrozenDict,
    _bool,
    _choice,
    _desc,
    _fail,
    _int,
    _int_opt,
    _set,
    _str,
)

# The reference example both sides default to (a scenario without sections pairs them).
REFERENCE_MASS = 0.1
REFERENCE_FORCE_BOUND = 1.0
DEFAULT_PERIOD_S = 1e-3  # 1 kHz: the loop period and the emulator tick


def _check_node_id(v: Any) -> int:
    """The axis node id: it must fit the 11-bit CAN id ``node_id << 5 | MsgType``."""
    return _int(v, "node_id", lo=0, hi=NODE_MAX)


_BUS_RESERVED = ("interface", "channel", "bitrate")


@dataclass(frozen=True)
class BusConfig:
    """python-can bus; None = not set here (CLI / env CAN_INTERFACE, CAN_CHANNEL decide)."""

    interface: str | None = None
    channel: str | int | None = None
    bitrate: int | None = None
    options: Mapping[str, Any] = field(default_factory=FrozenDict)

    def __post_init__(self) -> None:
        if self.interface is not None:
            _str(self.interface, "interface")
        ch = self.channel
        if ch is not None and (isinstance(ch, bool) or not isinstance(ch, str | int)):
            _fail("channel", f"expected a string or an integer, got {_desc(ch)}")
        if isinstance(ch, str):
            _str(ch, "channel")
        _set(self, "bitrate", _int_opt(self.bitrate, "bitrate", lo=1))
        opts = self.options
        if opts is None:
            opts = {}
        if not isinstance(opts, Mapping):
            _fail("options", f"expected a mapping of python-can keyword arguments, got {_desc(opts)}")
        for k in opts:
            if not isinstance(k, str):
                _fail("options", f"keys must be strings, got {_desc(k)}")
            if k in _BUS_RESERVED:
                _fail(f"options.{k}", f"set bus.{k} instead of bus.options.{k}")
        _set(self, "options", opts if isinstance(opts, FrozenDict) else FrozenDict(opts))


@dataclass(frozen=True)
class RealtimeConfig:
    """Real-time process setup (otsm_rt.rt); failures to get privileges only warn."""

    enabled: bool = True
    priority: int = 80
    cpus: tuple[int, ...] | None = None
    mlockall: bool = True
    gc: str = "freeze"
    timer_slack_ns: int | None = 1
    cpu_dma_latency_us: int | None = 0

    def __post_init__(self) -> None:
        _set(self, "enabled", _bool(self.enabled, "enabled"))
        _set(self, "priority", _int(self.priority, "priority", lo=1, hi=99))
        cpus = self.cpus
        if cpus is not None:
            if isinstance(cpus, numbers.Integral) and not isinstance(cpus, bool):
                cpus = (cpus,)
            if not isinstance(cpus, list | tuple):
                _fail("cpus", f"expected a list of CPU numbers or null, got {_desc(cpus)}")
            if not cpus:
                _fail("cpus", "must not be empty (use null for no affinity)")
            cpus = tuple(_int(c, "cpus", lo=0) for c in cpus)
            if len(set(cpus)) != len(cpus):
                _fail("cpus", f"duplicate CPU in {list(cpus)}")
        _set(self, "cpus", cpus)
        _set(self, "mlockall", _bool(self.mlockall, "mlockall"))
        _set(self, "gc", _choice(self.gc, "gc", GC_MODES, bool_alias={False: "off"}))
        _set(self, "timer_slack_ns", _int_opt(self.timer_slack_ns, "timer_slack_ns", lo=1))
        _set(self, "cpu_dma_latency_us", _int_opt(self.cpu_dma_latency_us, "cpu_dma_latency_us",
                                                  lo=0))
