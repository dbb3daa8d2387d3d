"""``otsm-controller``: the controller daemon's command line, on the shared daemon skeleton.

:class:`otsm_rt.daemon.Daemon` does the process steps (configuration, bus, real time, signals,
sd_notify, exit codes); this module adds the controller's options, its core
(:class:`otsm_rt.controller.ControllerCore`), its loop (:func:`otsm_rt.controller.run`, which
also sends READY/STOPPING and the final safe command) and its stats line on stderr
(``event=stats cycles=... latency_p99_us=... cpu_percent=...``).

Exit status: 0 = clean stop (``--duration``, SIGTERM/SIGINT, a STOP command); 2 = bad command
line or configuration (the message names the file and key) or the bus cannot be opened.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from typing import Any

from otsm_rt import log as olog
from otsm_rt.config import ControllerConfig, load_controller_config
from otsm_rt.controller import ControllerCore, run
from otsm_rt.daemon import Daemon
from otsm_rt.stats import format_id_counts

__all__ = ["PROG", "ControllerDaemon", "build_parser", "main"]

PROG = "otsm-controller"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="OTSM controller daemon: Encoder frames in, bounded ForceCommand out.")
    p.add_argument("--config", required=True, metavar="FILE", help="controller YAML file")
    p.add_argument("--channel", help="CAN channel (over $CAN_CHANNEL and bus.channel)")
    p.add_argument("--interface", help="python-can interface, e.g. socketcan, virtual")
    p.add_argument("--auto-enable", action="store_true",
                   help="go ACTIVE on the first valid feedback and after a cleared fault")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set law.alpha=0.5 (repeatable)")
    p.add_argument("--log-level", default=os.environ.get("OTSM_LOG_LEVEL", "info"),
                   help="debug, info, warning, error (default: info)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="stop cleanly after S seconds (benches, tests)")
    p.add_argument("--no-rt", action="store_true",
                   help="skip the real-time setup (SCHED_FIFO, mlockall, affinity, gc policy)")
    p.add_argument("--no-lean", action="store_true",
                   help="on SocketCAN, use python-can's generic recv/send path instead of the "
                        "lean raw-socket one (the start line says which runs)")
    return p


class ControllerDaemon(Daemon):
    """``otsm-controller`` on the daemon skeleton."""

    prog = PROG
    logger_name = "otsm.controller"
    cfg: ControllerConfig
    core: ControllerCore

    def build_parser(self) -> argparse.ArgumentParser:
        return build_parser()

    def load_config(self, args: argparse.Namespace) -> ControllerConfig:
        return load_controller_config(args.config, args.set)

    def bus_fields(self) -> dict[str, Any]:
        return {"config": self.cfg.source or self.args.config}

    def prepare(self) -> None:
        self.core = ControllerCore(self.cfg, auto_enable=self.args.auto_enable, log=self.log)

    def serve(self) -> int:
        return run(self.bus, self.core, self.notifier, duration=self.args.duration,
                   stop=self.stop, reopen=self.open_bus,
                   lean=False if self.args.no_lean else None)

    def report(self, usage: dict[str, Any]) -> None:
        st = self.core.stats()
        lat = st.pop("latency_us")
        olog.event(self.log, "stats", cycles=st["cycles"], commands=st["commands"],
                   safe_commands=st["safe_commands"], rejected=st["rejected_total"],
                   rejected_by_reason=",".join(f"{k}:{v}" for k, v in
                                               st["rejected_by_reason"].items()) or "none",
                   lost_frames=st["lost_frames"], error_frames=st["error_frames"],
                   send_failures=st["send_failures"], faults=st["faults"],
                   frames_sent=format_id_counts(self.core.sent_by_id),
                   superseded=st["superseded"], stale=st["stale"],
                   late_answers=st["late_answers"],
                   stale_by_drive=st["stale_by_drive"], overruns=st["overruns"],
                   overrun_max_ms=st["overrun_max_ms"], feedback_link=st["feedback_link"],
                   host_link=st["host_link"], foreign_frames=st["foreign_frames"],
                   bus_errors=",".join(f"{k}:{v}" for k, v in st["bus_errors"].items())
                   or "none",
                   latency_p50_us=_r(lat["p50"]), latency_p99_us=_r(lat["p99"]),
                   latency_p999_us=_r(lat["p999"]), latency_max_us=_r(lat["max_all"]),
                   **usage)


def _r(x: float | None) -> float | None:
    return None if x is None else round(x, 1)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``otsm-controller``. 0 = clean stop, 2 = bad config or bus cannot open."""
    return ControllerDaemon().main(argv)


if __name__ == "__main__":
    sys.exit(main())
