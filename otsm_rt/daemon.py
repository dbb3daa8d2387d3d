"""The process skeleton both daemons share (``otsm-controller``, ``otsm-plant``).

They start, run and stop the same way; only the configuration, the core and the loop differ.
:meth:`Daemon.main` is the template method (the way python-can's ``BusABC`` owns ``recv`` and a
backend fills in ``_recv_internal``); a daemon subclasses :class:`Daemon` and fills in hooks:

1. parse the command line (:meth:`~Daemon.build_parser`): a usage error exits 2, ``--help`` 0;
2. ``--log-level`` configures logging, ``--duration`` must be > 0 (else exit 2);
3. the configuration (:meth:`~Daemon.load_config`), before anything touches the bus: a
   :class:`~otsm_rt.config.ConfigError` exits 2 with its ``FILE: key: message``;
4. the bus (:meth:`~Daemon.open_bus`): a :class:`~otsm_rt.bus.BusOpenError` exits 2 naming
   interface and channel; then ``event=bus_open``;
5. :meth:`~Daemon.prepare`: build the core -- *before* real time, so that what it imports and
   allocates is in place first: a thread an import starts (numpy's OpenBLAS pool) would
   inherit SCHED_FIFO and, spinning, starve a one-CPU machine;
6. real time: :func:`otsm_rt.rt.setup_realtime` unless ``--no-rt``; the gc guard around the loop
   applies ``realtime.gc`` only where real time is on (``--no-rt`` or ``realtime.enabled:
   false``: gc left alone);
7. one :class:`~otsm_rt.sdnotify.Notifier` for the loop's READY/WATCHDOG/STATUS/STOPPING
   (``event=sd_notify`` when systemd gave a socket); SIGTERM/SIGINT set :attr:`Daemon.stop`;
8. :meth:`~Daemon.serve` (the loop) under the gc guard; then, also when it raised,
   :meth:`~Daemon.finish` (the last frames) and :meth:`~Daemon.report` (the one final stats
   line, with the process's CPU share); the bus is shut down and the notifier closed.

Exit status: what :meth:`~Daemon.serve` returns (0 = clean stop), :data:`EXIT_USAGE` (2) for a
bad command line, configuration or bus. The bus and sd_notify modules are imported after the
configuration is read: a daemon that defers its own heavy imports as well (the plant) answers
``--help`` and a bad file before python-can is loaded.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, ClassVar

from otsm_rt import log as olog
from otsm_rt import rt
from otsm_rt.config import ConfigError

if TYPE_CHECKING:
    import logging

    import can

    from otsm_rt.bus import BusSpec
    from otsm_rt.sdnotify import Notifier

__all__ = ["EXIT_OK", "EXIT_USAGE", "Daemon"]

EXIT_OK = 0
EXIT_USAGE = 2  # bad command line or configuration, or the bus cannot be opened


class Daemon:
    """One daemon process; :meth:`main` runs the steps, subclasses fill in the hooks.

    The parser must define ``--config``, ``--channel``, ``--interface``, ``--log-level``,
    ``--duration`` and ``--no-rt``; the configuration must have ``bus``, ``node_id`` and
    ``realtime``. The hooks read what the steps set: :attr:`args`, :attr:`cfg`, :attr:`log`,
    :attr:`spec`, :attr:`bus`, :attr:`notifier`, :attr:`realtime` (None under ``--no-rt``) and
    :attr:`stop`.
    """

    prog: ClassVar[str] = ""
    logger_name: ClassVar[str] = ""

    args: argparse.Namespace
    cfg: Any
    log: logging.Logger
    spec: BusSpec
    bus: can.BusABC
    notifier: Notifier
    realtime: rt.RealtimeReport | None
    stop: threading.Event

    # ------------------------------------------------------------------ hooks
    def build_parser(self) -> argparse.ArgumentParser:
        raise NotImplementedError

    def load_config(self, args: argparse.Namespace) -> Any:
        """The effective configuration; raises ConfigError naming the file and key."""
        raise NotImplementedError

    def bus_options(self) -> dict[str, Any]:
        """Keyword arguments for :func:`otsm_rt.bus.open_bus` (default: this axis' filters)."""
        return {"node_id": self.cfg.node_id}

    def bus_fields(self) -> dict[str, Any]:
        """Extra fields for the ``event=bus_open`` line."""
        return {}

    def prepare(self) -> None:
        """Build the core (and import what the loop needs), before the real-time setup."""

    def serve(self) -> int:
        """Run the loop until :attr:`stop` is set or ``--duration`` ends; the exit status."""
        raise NotImplementedError

    def finish(self) -> None:
        """After the loop, also when it raised: send the last frames (default: nothing)."""

    def report(self, usage: dict[str, Any]) -> None:
        """Print the one final stats line; *usage* holds ``cpu_percent`` and ``wall_s``."""

    # ------------------------------------------------------------------ steps
    def open_bus(self) -> can.BusABC:
        """The bus as configured (also what a loop reopens after its backend died)."""
        from otsm_rt.bus import open_bus

        return open_bus(self.cfg.bus, self.args.interface, self.args.channel,
                        **self.bus_options())

    def error(self, text: str) -> int:
        print(f"{self.prog}: error: {text}", file=sys.stderr, flush=True)
        return EXIT_USAGE

    def main(self, argv: Sequence[str] | None = None) -> int:
        """Entry point: the steps in the module docstring; returns the exit status."""
        try:
            args = self.args = self.build_parser().parse_args(argv)
        except SystemExit as e:  # argparse: --help (0) or a usage error (2)
            return int(e.code or 0) if not isinstance(e.code, str) else EXIT_USAGE
        try:
            olog.configure(args.log_level)
        except ValueError as exc:
            return self.error(f"--log-level: {exc}")
        if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
            return self.error(f"--duration: must be a positive number of seconds, "
                              f"got {args.duration:g}")
        try:
            self.cfg = self.load_config(args)
        except ConfigError as exc:
            return self.error(str(exc))

        from otsm_rt.bus import BusOpenError, describe, resolve_bus
        from otsm_rt.sdnotify import Notifier

        self.log = olog.get_logger(self.logger_name)
        spec = self.spec = resolve_bus(self.cfg.bus, args.interface, args.channel)
        try:
            self.bus = self.open_bus()
        except BusOpenError as exc:
            return self.error(str(exc))
        olog.event(self.log, "bus_open", bus=describe(self.bus), interface=spec.interface,
                   channel=spec.channel, source=spec.source, **self.bus_fields())
        self.notifier = Notifier(unset_environment=True)
        try:
            return self._run()
        finally:
            self.bus.shutdown()  # idempotent: a loop may have shut it down already
            self.notifier.close()

    def _run(self) -> int:
        self.prepare()
        gc_mode = self._setup_realtime()
        n = self.notifier
        if n.enabled:
            olog.event(self.log, "sd_notify", socket=n.address,
                       watchdog_interval_s=n.watchdog_interval_s,
                       watchdog=n.watchdog_reason or "on")
        self.stop = threading.Event()
        restore = rt.install_stop_handlers(self.stop)
        cpu0 = time.process_time()
        t0 = time.monotonic()
        try:
            with rt.GcGuard(gc_mode):
                return self.serve()
        finally:
            restore()
            self.finish()
            wall = time.monotonic() - t0
            cpu = time.process_time() - cpu0
            self.report({"cpu_percent": round(100.0 * cpu / wall, 2) if wall > 0 else None,
                         "wall_s": round(wall, 3)})

    def _setup_realtime(self) -> str:
        """Apply the real-time policy; return the gc mode for the guard around the loop."""
        if self.args.no_rt:
            olog.event(self.log, "realtime", skipped="--no-rt")
            self.realtime = None
            return "off"
        cfg = self.cfg.realtime
        self.realtime = rt.setup_realtime(cfg, self.log)  # logs event=realtime with what it got
        return cfg.gc if cfg.enabled else "off"
