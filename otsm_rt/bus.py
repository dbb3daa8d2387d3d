"""Open the python-can bus for one axis, with kernel filters, error frames and clear errors.

Why a module of its own: the controller, the emulator and the tools must resolve the bus the same
way, so a unit started with ``CAN_CHANNEL=can1`` or ``--channel vcan0`` talks to the same bus
everywhere. Precedence (first wins) for interface and channel: the caller's arguments (the CLI
``--interface/--channel``) > environment ``CAN_INTERFACE``/``CAN_CHANNEL`` > the YAML ``bus:``
section > python-can's own configuration (``can.rc``, ``~/.canrc``, ``/etc/can.conf``). Other
python-can keyword arguments given in code win over ``bus.options`` and ``bus.bitrate``.
"""

from __future__ import annotations

import errno
import os
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import can

__all__ = [
    "BusOpenError",
    "BusSpec",
    "CAN_ERR_BUSOFF",
    "CAN_ERR_CRTL",
    "CAN_ERR_CRTL_ACTIVE",
    "CAN_ERR_RESTARTED",
    "ENV_CHANNEL",
    "ERROR_REASONS",
    "error_reasons",
    "ENV_INTERFACE",
    "axis_filters",
    "describe",
    "send_final",
    "open_bus",
    "resolve_bus",
]

ENV_INTERFACE = "CAN_INTERFACE"
ENV_CHANNEL = "CAN_CHANNEL"

# Error-frame class bits (linux/can/error.h). python-can puts them in ``arbitration_id``.
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
# data[1] of a CAN_ERR_CRTL frame: controller status. 0x40 = "recovered to error-active".
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_WARNING = 0x04 | 0x08     # RX / TX error counter reached the warning level (96)
CAN_ERR_CRTL_PASSIVE = 0x10 | 0x20     # RX / TX error counter reached error-passive (128)
CAN_ERR_CRTL_ACTIVE = 0x40

#: What an error frame can report, in the order :func:`error_reasons` lists them. Counted by
#: the controller per reason; only ``error_passive`` (with ``watchdog.bus_error_fault``) and
#: ``bus_off`` are faults: the others are transients CAN recovers from by itself (a stuff or
#: form error, a missing ACK, a warning level, a lost arbitration are retried in hardware).
ERROR_REASONS = ("tx_timeout", "lost_arbitration", "rx_overflow", "tx_overflow",
                 "error_warning", "error_passive", "error_active", "protocol", "transceiver",
                 "ack", "bus_off", "bus_error", "restarted")  # the order of _ERROR_TABLE


#: (error class bit, data[1] controller-status mask or 0 for the class alone, reason).
_ERROR_TABLE = (
    (CAN_ERR_TX_TIMEOUT, 0, "tx_timeout"),
    (CAN_ERR_LOSTARB, 0, "lost_arbitration"),
    (CAN_ERR_CRTL, CAN_ERR_CRTL_RX_OVERFLOW, "rx_overflow"),
    (CAN_ERR_CRTL, CAN_ERR_CRTL_TX_OVERFLOW, "tx_overflow"),
    (CAN_ERR_CRTL, CAN_ERR_CRTL_WARNING, "error_warning"),
    (CAN_ERR_CRTL, CAN_ERR_CRTL_PASSIVE, "error_passive"),
    (CAN_ERR_CRTL, CAN_ERR_CRTL_ACTIVE, "error_active"),
    (CAN_ERR_PROT, 0, "protocol"),
    (CAN_ERR_TRX, 0, "transceiver"),
    (CAN_ERR_ACK, 0, "ack"),
    (CAN_ERR_BUSOFF, 0, "bus_off"),
    (CAN_ERR_BUSERROR, 0, "bus_error"),
    (CAN_ERR_RESTARTED, 0, "restarted"),
)


def error_reasons(msg: can.Message) -> list[str]:
    """The reasons (names from :data:`ERROR_REASONS`) one SocketCAN error frame reports.

    ``bus_error`` is CAN_ERR_BUSERROR, the generic "a bus error was seen" class that drivers
    with berr-reporting send along with the protocol details. Pure: testable without a bus.
    """
    cls = msg.arbitration_id
    data = bytes(msg.data)
    ctrl = data[1] if len(data) > 1 else 0
    return [name for bit, mask, name in _ERROR_TABLE
            if cls & bit and (not mask or ctrl & mask)]


_SOCKETCAN_HINT = (
    "run inside a CAN-capable kernel: `otsm-vcan up` on a normal Linux host, "
    "or `python tools/uml_run.py -- <command>` where the kernel has no CAN"
)


class BusOpenError(RuntimeError):
    """The bus could not be opened; ``str()`` names interface, channel and the likely cause."""

    def __init__(self, interface: str | None, channel: Any, message: str) -> None:
        self.interface = interface
        self.channel = channel
        self.message = message
        super().__init__(f"cannot open CAN bus interface={interface} channel={channel}: {message}")


@dataclass(frozen=True)
class BusSpec:
    """The resolved bus parameters, and where interface/channel came from (for the log line)."""

    interface: str | None
    channel: Any
    kwargs: dict[str, Any] = field(default_factory=dict)
    source: str = "python-can config"


def axis_filters(node_id: int, types: Iterable[int] | None = None) -> list[dict[str, Any]]:
    """python-can ``can_filters`` for this axis' controller inputs (standard 11-bit ids only).

    Uses :func:`otsm_rt.codec.can_filters` (the wire-format owner); imported lazily so that
    ``bus.py`` stays usable by tools that never decode frames.
    """
    from otsm_rt import codec

    if types is None:
        types = (codec.MsgType.ENCODER, codec.MsgType.SETPOINT, codec.MsgType.CONTROL)
    return list(codec.can_filters(node_id, list(types)))


def resolve_bus(bus_cfg: Any = None, interface: str | None = None, channel: Any = None,
                env: Mapping[str, str] | None = None, **kwargs: Any) -> BusSpec:
    """Merge the sources in precedence order; pure (no I/O) so it is testable without a bus.

    ``bus_cfg`` is a :class:`otsm_rt.config.BusConfig` (``interface``, ``channel``, ``bitrate``,
    ``options``) or None. ``interface``/``channel`` are the caller's explicit values (the CLI);
    ``kwargs`` are further python-can keyword arguments, which win over ``bus.options`` and
    ``bus.bitrate``.
    """
    env = os.environ if env is None else env
    merged: dict[str, Any] = {}
    if bus_cfg is not None:
        merged.update(dict(getattr(bus_cfg, "options", None) or {}))
        bitrate = getattr(bus_cfg, "bitrate", None)
        if bitrate is not None:
            merged["bitrate"] = bitrate
    merged.update(kwargs)

    def pick(key: str, cli: Any, env_key: str) -> tuple[Any, str]:
        if cli is not None and cli != "":
            return cli, "command line"
        if env.get(env_key):
            return env[env_key], f"${env_key}"
        cfg_val = getattr(bus_cfg, key, None) if bus_cfg is not None else None
        if cfg_val is not None and cfg_val != "":
            return cfg_val, "config file"
        return None, "python-can config"

    iface, iface_src = pick("interface", interface, ENV_INTERFACE)
    chan, chan_src = pick("channel", channel, ENV_CHANNEL)
    source = iface_src if iface_src == chan_src else f"interface from {iface_src}, channel from {chan_src}"
    return BusSpec(interface=iface, channel=chan, kwargs=merged, source=source)


def _explain(exc: BaseException, interface: str | None, channel: Any) -> str:
    """Turn the usual failures into a sentence a user can act on."""
    code = getattr(exc, "errno", None)
    if code is None and isinstance(getattr(exc, "error_code", None), int):
        code = exc.error_code  # python-can CanError
    cause = exc.__cause__
    if code is None and isinstance(cause, OSError):
        code = cause.errno
    name = errno.errorcode.get(code, "") if isinstance(code, int) else ""
    detail = f"{exc} (errno {code} {name})" if name else str(exc) or type(exc).__name__
    if code == errno.EAFNOSUPPORT:
        return f"kernel has no CAN support: {detail}; {_SOCKETCAN_HINT}"
    if code == errno.ENODEV:
        return (f"no such CAN network interface {channel!s}: {detail}; bring it up "
                f"(`otsm-vcan up` for vcan0, or `ip link set {channel} up type can bitrate ...`)")
    if code == errno.ENETDOWN:
        return f"CAN interface {channel!s} is down: {detail}; `ip link set {channel} up`"
    if code in (errno.EPERM, errno.EACCES):
        return f"permission denied: {detail}"
    if isinstance(exc, can.CanInterfaceNotImplementedError) and interface is None:
        return (f"no CAN interface configured ({detail}); pass --interface/--channel, set "
                f"${ENV_INTERFACE}/${ENV_CHANNEL}, or set bus.interface in the config file")
    return detail


def _keep_error_frames(bus: can.BusABC) -> None:
    """Let error frames through python-can's *software* filter fallback.

    An error frame's ``arbitration_id`` holds its error class, so id/mask filters would drop it
    on backends that filter in software (virtual, or socketcan when the kernel refuses the
    filter). The kernel path is unaffected: SocketCAN delivers error frames through
    ``CAN_RAW_ERR_FILTER`` independently of ``CAN_RAW_FILTER``.
    """
    original = bus._matches_filters

    def matches(msg: can.Message) -> bool:
        return msg.is_error_frame or original(msg)

    bus._matches_filters = matches  # type: ignore[method-assign]


def open_bus(bus_cfg: Any = None, interface: str | None = None, channel: Any = None, *,
             node_id: int | None = None, filter_types: Iterable[int] | None = None,
             env: Mapping[str, str] | None = None, **kwargs: Any) -> can.BusABC:
    """Open the bus; with ``node_id``, install kernel filters for this axis' inputs only.

    SocketCAN: ``receive_own_messages=False`` and error frames on (python-can's default) unless
    the caller says otherwise. Raises :class:`BusOpenError` naming interface/channel and cause.
    """
    spec = resolve_bus(bus_cfg, interface, channel, env=env, **kwargs)
    params = dict(spec.kwargs)
    if node_id is not None and "can_filters" not in params:
        params["can_filters"] = axis_filters(node_id, filter_types)
    if spec.interface == "socketcan":
        params.setdefault("receive_own_messages", False)
        params.setdefault("ignore_rx_error_frames", False)
    elif spec.interface == "virtual":
        params.setdefault("receive_own_messages", False)
    try:
        bus = can.Bus(interface=spec.interface, channel=spec.channel, **params)
    except (OSError, can.CanError, ValueError, TypeError, ImportError) as exc:
        raise BusOpenError(spec.interface, spec.channel, _explain(exc, spec.interface,
                                                                   spec.channel)) from exc
    if params.get("can_filters"):
        _keep_error_frames(bus)
    return bus


def describe(bus: can.BusABC) -> str:
    """One-line description for logs (``socketcan channel 'vcan0'``)."""
    return str(getattr(bus, "channel_info", None) or type(bus).__name__)


def send_final(bus: can.BusABC, msgs: Iterable[can.Message], timeout: float = 0.1) -> bool:
    """Send the last frames of a run and wait (bounded) until the last one has left the socket.

    Deliberately not ``bus.flush_tx_buffer()``: in python-can that *discards* queued frames --
    the opposite of what a shutdown needs. On SocketCAN we switch on ``CAN_RAW_RECV_OWN_MSGS``
    (and let our own id through the kernel filter) *before* sending, then wait for the echo of
    the last frame: drivers with ``IFF_ECHO`` echo on TX completion, so the echo means it and
    everything queued before it is on the wire. The in-process ``virtual`` bus is synchronous.
    Returns True when delivery was confirmed; raises nothing (the caller is shutting down).
    """
    msgs = list(msgs)
    if not msgs:
        return True
    last = msgs[-1]
    sock = getattr(bus, "socket", None)
    echo = type(bus).__name__ == "SocketcanBus" and sock is not None
    if echo:
        try:
            from can.interfaces.socketcan import constants

            filters = bus.filters
            if filters:
                ids = {m.arbitration_id for m in msgs}
                bus.set_filters(list(filters) + [
                    {"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(ids)])
            sock.setsockopt(constants.SOL_CAN_RAW, constants.CAN_RAW_RECV_OWN_MSGS, 1)
        except (OSError, can.CanError):
            echo = False
    sent_all = True
    for m in msgs:
        try:
            bus.send(m)
        except (OSError, can.CanError):
            sent_all = False
    if not echo:
        return sent_all and type(bus).__name__ == "VirtualBus"
    deadline = time.monotonic() + timeout
    want = bytes(last.data)
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        try:
            rx = bus.recv(left)
        except (OSError, can.CanError):
            return False
        if rx is None:
            return False
        if not rx.is_rx and rx.arbitration_id == last.arbitration_id and bytes(rx.data) == want:
            return sent_all
