"""``otsm-ctl move POSITION``: send a Setpoint; with ``--wait``, until the axis is there.

``--wait`` returns when |position - POSITION| stayed below ``--tolerance`` over ``--hold``
seconds of Encoder frames (their receive timestamps) and prints how long the axis took to get
there; exit 1 when that does not happen within ``--timeout``, or when the controller is not (or
no longer) ACTIVE -- a set point sent to a READY controller is kept, but the axis does not move
until ``otsm-ctl enable``.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

from otsm_rt.codec import EncodeError, MsgType, State
from otsm_tools.ctl.axis import PositionHold
from otsm_tools.ctl.session import (
    DEFAULT_TIMEOUT_S,
    Session,
    UsageError,
    bus_options,
    error,
    positive,
    summary,
)

TOLERANCE = 1e-3
HOLD_S = 0.05
WAIT_TIMEOUT_S = 10.0
TYPES = (MsgType.CONTROLLER_STATUS, MsgType.ENCODER, MsgType.SETPOINT)


def add_subparser(sub: Any) -> None:
    p = sub.add_parser("move", parents=[bus_options()], help="send a set point (and wait)",
                       description=summary(__doc__))
    p.add_argument("position", type=float, metavar="POSITION", help="target position (units)")
    p.add_argument("--velocity", type=float, default=0.0, metavar="V",
                   help="target velocity (units/s): the reference becomes the ramp "
                   "POSITION + V*t (default 0)")
    p.add_argument("--wait", action="store_true",
                   help="return when the axis holds POSITION within the tolerance")
    p.add_argument("--tolerance", type=positive, default=TOLERANCE, metavar="T",
                   help=f"|position - POSITION| bound for --wait (default {TOLERANCE:g})")
    p.add_argument("--hold", type=positive, default=HOLD_S, metavar="S",
                   help=f"... held for S seconds of Encoder frames (default {HOLD_S:g})")
    p.add_argument("--timeout", type=positive, metavar="S",
                   help=f"give up after S seconds (default {WAIT_TIMEOUT_S:g} with --wait, else "
                   f"{DEFAULT_TIMEOUT_S:g} for the first ControllerStatus)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not math.isfinite(args.position) or not math.isfinite(args.velocity):
        raise UsageError("POSITION and --velocity must be finite numbers")
    if args.wait and args.velocity != 0.0:
        raise UsageError("--wait needs --velocity 0: with a velocity the reference is a ramp, "
                         "the axis never holds POSITION")
    timeout = args.timeout or (WAIT_TIMEOUT_S if args.wait else DEFAULT_TIMEOUT_S)
    with Session(args, TYPES) as s:
        try:
            frames = s.commander.setpoint(args.position, args.velocity)
        except EncodeError as exc:
            raise UsageError(str(exc)) from exc
        ax = s.axis
        if not s.wait_status(min(timeout, DEFAULT_TIMEOUT_S)):
            error(s.no_controller(min(timeout, DEFAULT_TIMEOUT_S)))
            return 1
        t_sent = s.send(frames)
        target = f"{args.position:g}" + (f" (velocity {args.velocity:g})" if args.velocity else "")
        if not args.wait:
            note = "" if ax.state == State.ACTIVE else (
                f"; the controller is {ax.describe_state()}: the axis moves once ACTIVE "
                "(otsm-ctl enable)")
            print(f"move: set point {target} sent to {s.where}{note}")
            return 0
        if ax.state != State.ACTIVE:
            error(f"move --wait: the controller is {ax.describe_state()}, not ACTIVE: the set "
                  f"point {target} is kept but the axis does not move (otsm-ctl enable)")
            return 1
        hold = PositionHold(args.position, args.tolerance, args.hold)

        def settled(axis: Any, frame: Any) -> None:
            if axis is ax and frame is ax.encoder and ax.encoder_t >= t_sent:
                hold.sample(ax.encoder_t, ax.encoder.position)

        def finished() -> bool:
            return hold.reached is not None or (ax.status_t >= t_sent
                                                and ax.state != State.ACTIVE)

        s.link.pump(s.view, timeout, finished, settled)
        if hold.reached is not None:
            print(f"move: {s.where} at {args.position:g} +- {args.tolerance:g} after "
                  f"{hold.reached - t_sent:.3f} s (held {args.hold:g} s; position "
                  f"{ax.encoder.position if ax.encoder else math.nan:.6f})")
            return 0
        pos = ax.encoder.position if ax.encoder is not None and ax.encoder_t >= t_sent else None
        where = ("no Encoder frame since the set point" if pos is None else
                 f"position {pos:.6f}, {abs(pos - args.position):.3g} from {args.position:g}")
        why = (f"the controller left ACTIVE: {ax.describe_state()}"
               if ax.state != State.ACTIVE else f"not within {args.tolerance:g} for "
               f"{args.hold:g} s after {timeout:g} s")
        error(f"move --wait: {why}; {where} ({s.where})")
        return 1

