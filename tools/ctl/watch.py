"""``otsm-ctl watch``: every axis on the bus, one row each, refreshed in place (Ctrl-C quits).

Columns: state and faults, regime, x1 (``x - x_ref(t)``, the set point's ramp rebuilt from the
frames as the recorder does; ``-`` before a Setpoint was seen), u (the last ForceCommand force), p99 of ControllerStatus.latency_us, rejected frames
(ControllerStatus.rejected_total), the emulator's state when there is one, and how long ago the
axis' last frame came. ``--once`` listens for ``--listen`` seconds, prints one table and exits
(scripts, tests, a terminal that is not one).
"""

from __future__ import annotations

import argparse
import time
from datetime import datetime
from typing import Any

from otsm_tools.ctl.axis import AxisView, BusView
from otsm_tools.ctl.screen import Screen
from otsm_tools.ctl.session import Session, bus_options, error, positive, summary

REFRESH_S = 0.25
ONCE_LISTEN_S = 0.5
STALE_S = 1.0
HEADER = (f"{'node':>4}  {'state':<28} {'regime':<9} {'x1':>11} {'u':>9} {'lat p99 us':>10} "
          f"{'rejects':>7}  {'emulator':<16} {'last':>6}")


def _row(ax: AxisView, now: float) -> str:
    d = ax.as_dict()
    x1 = "-" if d["x1"] is None else f"{d['x1']:.3e}"
    u = "-" if d["force"] is None else f"{d['force']:.4g}"
    p99 = d["latency_us"]["p99"]
    rej = "-" if d["rejected_total"] is None else str(d["rejected_total"])
    emu = d["emulator"]["state"] if d["emulator"] else "-"
    age = now - ax.last_t
    last = f"{age:.1f}s" + ("!" if age > STALE_S else "")
    return (f"{ax.node:>4}  {ax.describe_state():<28.28} {d['regime'] or '-':<9} {x1:>11} "
            f"{u:>9} {'-' if p99 is None else f'{p99:.0f}':>10} {rej:>7}  {emu:<16} "
            f"{last:>6}")


def format_table(view: BusView, where: str, now: float | None = None) -> str:
    """The whole view: a title line, the header and one row per axis, by node id."""
    now = time.time() if now is None else now
    stamp = datetime.fromtimestamp(now).strftime("%H:%M:%S")
    lines = [f"otsm-ctl watch  {where}  {stamp}  ({len(view.axes)} axes; Ctrl-C quits)", HEADER]
    lines += [_row(view.axes[n], now) for n in sorted(view.axes)]
    if not view.axes:
        lines.append("  (no otsm-rt frame seen yet)")
    extra = []
    if view.bad_frames:
        extra.append("undecodable frames: " + ", ".join(f"{k} {v}" for k, v in
                                                         sorted(view.bad_frames.items())))
    if view.error_frames:
        extra.append(f"error frames: {view.error_frames}")
    return "\n".join(lines + extra)


def add_subparser(sub: Any) -> None:
    p = sub.add_parser("watch", parents=[bus_options(node=False)],
                       help="live table of every axis on the bus",
                       description=summary(__doc__))
    p.add_argument("--once", action="store_true", help="print one table and exit")
    p.add_argument("--listen", type=positive, default=ONCE_LISTEN_S, metavar="S",
                   help=f"with --once: listen this long first (default {ONCE_LISTEN_S:g} s)")
    p.add_argument("--refresh", type=positive, default=REFRESH_S, metavar="S",
                   help=f"redraw interval (default {REFRESH_S:g} s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    with Session(args, all_nodes=True) as s:
        where = s.link.description
        if args.once:
            s.link.pump(s.view, args.listen)
            print(format_table(s.view, where))
            if not s.view.axes:
                error(f"no otsm-rt frame on {where} within {args.listen:g} s")
                return 1
            return 0
        with Screen() as screen:
            try:
                while True:
                    screen.draw(format_table(s.view, where))
                    s.link.pump(s.view, args.refresh)
            except KeyboardInterrupt:
                return 0
