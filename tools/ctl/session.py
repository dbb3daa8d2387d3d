"""What every ``otsm-ctl`` subcommand shares: the bus options, the axis, the first status frame.

Exit status of every subcommand: 0 done, 1 the axis did not do it (no controller on the bus, a
refused command, a timeout: the message says which), 2 bad usage, configuration or bus.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterable
from typing import Any

from otsm_rt.codec import NODE_MAX, MsgType
from otsm_tools.ctl.axis import AxisView, BusView, Commander
from otsm_tools.ctl.link import CounterStore, Link, type_filters

PROG = "otsm-ctl"
DEFAULT_TIMEOUT_S = 1.0

#: Everything an operator view reads (EmulatorDebug, 1 kHz, only where a command needs it).
VIEW_TYPES = tuple(t for t in MsgType if t != MsgType.EMULATOR_DEBUG)


class UsageError(Exception):
    """A bad option, configuration or bus: exit 2 with this message."""


def summary(doc: str | None) -> str:
    """The first paragraph of a module docstring, as argparse help (no reST markup)."""
    return (doc or "").split("\n\n")[0].replace("``", "")


def error(text: str) -> None:
    print(f"{PROG}: error: {text}", file=sys.stderr)


def node_id(text: str) -> int:
    try:
        n = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 0 <= n <= NODE_MAX:
        raise argparse.ArgumentTypeError(f"node {n} is not in 0..{NODE_MAX}")
    return n


def positive(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not x > 0 or x == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return x


def bus_options(*, node: bool = True) -> argparse.ArgumentParser:
    """The parent parser of every subcommand (python-can conventions, as the other tools)."""
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("bus and axis")
    g.add_argument("--interface", help="python-can interface (socketcan, virtual, ...); "
                   "default: $CAN_INTERFACE, the config's bus.interface, python-can's config")
    g.add_argument("--channel", help="CAN channel (e.g. can0, vcan0); default: $CAN_CHANNEL, "
                   "the config's bus.channel, python-can's config")
    g.add_argument("--config", metavar="FILE",
                   help="the axis' controller YAML (e.g. /etc/otsm/axis0.yaml): its bus: "
                   "section and axis.node_id")
    if node:
        g.add_argument("--node", type=node_id, metavar="N",
                       help="axis node id 0..63 (default: the config's axis.node_id, else 0)")
    return p


def timeout_option(p: argparse.ArgumentParser, default: float, what: str) -> None:
    p.add_argument("--timeout", type=positive, default=default, metavar="S",
                   help=f"{what} (default {default:g} s)")


class Session:
    """The bus, the view of the bus, the axis and its command builder for one subcommand run."""

    def __init__(self, args: argparse.Namespace, types: Iterable[MsgType] = VIEW_TYPES,
                 all_nodes: bool = False) -> None:
        from otsm_rt.bus import BusOpenError

        self.opened = time.monotonic()
        bus_cfg = None
        cfg_node = 0
        if args.config:
            from otsm_rt.config import ConfigError, load_controller_config

            try:
                cfg = load_controller_config(args.config)
            except ConfigError as exc:
                raise UsageError(str(exc)) from exc
            bus_cfg, cfg_node = cfg.bus, cfg.node_id
        node = getattr(args, "node", None)
        self.node = cfg_node if node is None else node
        self.view = BusView()
        if all_nodes:
            filters = type_filters(types)
        else:  # this axis, and who else has a controller (for "no ControllerStatus" messages)
            filters = type_filters(types, self.node) + type_filters([MsgType.CONTROLLER_STATUS])
        try:
            self.link = Link.open(bus_cfg, args.interface, args.channel, filters)
        except BusOpenError as exc:
            raise UsageError(str(exc)) from exc
        self.store = CounterStore()
        self.commander = Commander(self.node, **self.store.load(self.link.channel, self.node))

    def elapsed(self) -> float:
        """Seconds since the bus was opened."""
        return time.monotonic() - self.opened

    @property
    def axis(self) -> AxisView:
        return self.view.axis(self.node)

    @property
    def where(self) -> str:
        return f"node {self.node} on {self.link.description}"

    def send(self, msgs: list[Any]) -> float:
        """Send, then remember the counters for the next run; the wall time of the send."""
        t = self.link.send(msgs)
        self.store.save(self.link.channel, self.node, self.commander.counters)
        return t

    def wait_status(self, timeout: float, after: float | None = None) -> bool:
        """Wait for a ControllerStatus (received after wall time *after*, if given)."""
        ax = self.axis

        def seen() -> bool:
            return ax.status is not None and (after is None or ax.status_t >= after)

        return self.link.pump(self.view, timeout, seen)

    def no_controller(self, timeout: float) -> str:
        """The message for "no ControllerStatus": node, channel, and the nodes that did talk."""
        others = sorted(n for n, a in self.view.axes.items()
                        if a.status is not None and n != self.node)
        text = (f"no ControllerStatus from {self.where} within {timeout:g} s: is otsm-controller "
                f"running for this axis (axis.node_id {self.node}) on this channel?")
        if others:
            text += f" ControllerStatus seen from node(s) {', '.join(map(str, others))}"
        return text

    def close(self) -> None:
        self.link.close()

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
