"""``otsm-ctl status``: listen to one axis for a moment and say how it is.

State, faults by name, regime, position/velocity, set point (the last Setpoint frame seen, if
any), x1, force, reaction latency, rejects by reason and the emulator's status when there is
one. ``--json`` prints one object (keys: :meth:`otsm_tools.ctl.axis.AxisView.as_dict`);
``--watch`` refreshes the text in place until Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from otsm_rt.codec import Reject
from otsm_tools.ctl.axis import AxisView
from otsm_tools.ctl.screen import Screen
from otsm_tools.ctl.session import (
    DEFAULT_TIMEOUT_S,
    Session,
    bus_options,
    error,
    positive,
    summary,
    timeout_option,
)

LISTEN_S = 0.3
REFRESH_S = 0.25


def _num(x: float | None, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def format_status(ax: AxisView, where: str) -> str:
    """The human-readable status block of one axis."""
    d = ax.as_dict()
    lat = d["latency_us"]
    lines = [f"axis {where}",
             f"  state       {d['state'] or '- (no ControllerStatus)'}"
             + ("   (output safe)" if d["safe"] else ""),
             f"  faults      {', '.join(d['faults']) or 'none'}",
             f"  regime      {d['regime'] or '-'}"]
    if d["position"] is None:
        lines.append("  position    - (no Encoder frame)")
    else:
        st = d["encoder_status"]
        lines.append(f"  position    {d['position']:.6f}   velocity {d['velocity']:.4f}"
                     + (f"   (drive status 0x{st:X})" if st else ""))
    sp = d["setpoint"]
    lines.append("  set point   - (no Setpoint frame seen)" if sp is None else
                 f"  set point   {sp['position']:.6f}   velocity {sp['velocity']:.4f}"
                 f"   x1 {d['x1']:.3g}")
    lines.append(f"  force       {_num(d['force'], '.6g')}")
    lines.append(f"  latency     last {_num(lat['last'], 'd')} us   p99 {_num(lat['p99'], '.0f')}"
                 f" us   max {_num(lat['max'], '.0f')} us   ({lat['samples']} status frames)")
    by_reason = ", ".join(f"{k} {v}" for k, v in d["rejects"].items() if v) or "none"
    lines.append(f"  rejected    {_num(d['rejected_total'], 'd')} frames;  by reason: "
                 f"{by_reason}  ({d['reject_reasons_seen']} of {len(Reject)} reasons seen)")
    emu = d["emulator"]
    if emu is not None:
        inj = ", ".join(f"{k} {v}" for k, v in emu["injected"].items() if v) or "none"
        lines.append(f"  emulator    {emu['state']}   flags {', '.join(emu['flags']) or 'none'}"
                     f"   missed periods {emu['missed_periods']}   lateness max "
                     f"{emu['lateness_max_us']} us   injected faults: {inj}")
    return "\n".join(lines)


def add_subparser(sub: Any) -> None:
    p = sub.add_parser("status", parents=[bus_options()], help="state of one axis",
                       description=summary(__doc__))
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument("--watch", action="store_true", help="refresh in place until Ctrl-C")
    p.add_argument("--listen", type=positive, default=LISTEN_S, metavar="S",
                   help=f"listen this long before reporting (default {LISTEN_S:g} s)")
    timeout_option(p, DEFAULT_TIMEOUT_S, "give up when no ControllerStatus came within S s")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    with Session(args) as s:
        if not s.wait_status(max(args.timeout, args.listen)):
            error(s.no_controller(max(args.timeout, args.listen)))
            return 1
        s.link.pump(s.view, args.listen - s.elapsed())
        if not args.watch:
            print(json.dumps(s.axis.as_dict() | {"bus": s.link.description}) if args.json
                  else format_status(s.axis, s.where))
            return 0
        with Screen() as screen:
            try:
                while True:
                    text = (json.dumps(s.axis.as_dict()) if args.json
                            else format_status(s.axis, s.where))
                    age = time.time() - s.axis.status_t
                    if age > 1.0:
                        text += f"\n  (no ControllerStatus for {age:.1f} s)"
                    screen.draw(text)
                    s.link.pump(s.view, REFRESH_S)
            except KeyboardInterrupt:
                return 0

