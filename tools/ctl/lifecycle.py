"""``otsm-ctl enable|disable|clear|stop``: send the Control frame, wait for the state change.

The command is confirmed on ``ControllerStatus`` (see :func:`otsm_tools.ctl.axis.command_done`):
ENABLE -> ACTIVE, DISABLE -> READY (output safe), CLEAR_FAULT -> no faults (READY, INIT while
feedback is still missing, ACTIVE with --auto-enable), STOP -> STOPPED or the status frames end.
Without the change within ``--timeout`` the exit status is 1 and the message names the state and
the faults seen, e.g. ``CLEAR_FAULT refused: still FAULT (LIMIT)``.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from otsm_rt.codec import ControlCmd, MsgType
from otsm_tools.ctl.axis import command_done, refusal
from otsm_tools.ctl.session import (
    DEFAULT_TIMEOUT_S,
    Session,
    bus_options,
    error,
    timeout_option,
)

COMMANDS: dict[str, tuple[ControlCmd, str]] = {
    "enable": (ControlCmd.ENABLE, "READY -> ACTIVE: the control law drives the axis"),
    "disable": (ControlCmd.DISABLE, "ACTIVE -> READY: safe command (u = 0)"),
    "clear": (ControlCmd.CLEAR_FAULT, "clear a latched fault (refused while its cause persists)"),
    "stop": (ControlCmd.STOP, "stop the controller process (safe command, then it exits)"),
}
#: STOP is also confirmed by silence: no ControllerStatus for this many status intervals.
STOP_SILENT_INTERVALS = 4
TYPES = (MsgType.CONTROLLER_STATUS, MsgType.CONTROLLER_REJECTS, MsgType.CONTROL)


def add_subparsers(sub: Any) -> None:
    for name, (cmd, text) in COMMANDS.items():
        p = sub.add_parser(name, parents=[bus_options()], help=text,
                           description=f"Send Control {cmd.name} and wait for ControllerStatus "
                           f"to show it: {text}.")
        timeout_option(p, DEFAULT_TIMEOUT_S, "wait this long for the state change")
        p.set_defaults(func=run, command=cmd)


def run(args: argparse.Namespace) -> int:
    cmd: ControlCmd = args.command
    with Session(args, TYPES) as s:
        ax = s.axis
        # STOP is also confirmed by the status frames ending: learn their interval first.
        need = 2 if cmd == ControlCmd.STOP else 1
        if not s.link.pump(s.view, args.timeout, lambda: ax.status_frames >= need):
            if ax.status is None:
                error(s.no_controller(args.timeout))
                return 1
        before = ax.status
        assert before is not None
        was = ax.describe_state()
        if cmd != ControlCmd.STOP and command_done(cmd, before):
            print(f"{cmd.name}: nothing to do, {s.where} is {was}")
            return 0
        t_sent = s.send(s.commander.control(cmd))
        t0 = time.monotonic()

        def fresh() -> bool:
            return ax.status_t >= t_sent

        def done() -> bool:
            if fresh() and ax.status is not None and command_done(cmd, ax.status):
                return True
            if cmd != ControlCmd.STOP:
                return False
            gap = ax.status_interval if ax.status_interval > 0 else 0.05
            return time.time() - max(ax.status_t, t_sent) > STOP_SILENT_INTERVALS * gap

        ok = s.link.pump(s.view, args.timeout, done)
        ms = (time.monotonic() - t0) * 1e3
        if ok:
            now = ax.describe_state() if fresh() else "no more ControllerStatus (stopped)"
            print(f"{cmd.name}: {s.where}: {was} -> {now} in {ms:.0f} ms")
            return 0
        if not fresh():
            error(f"{cmd.name}: no ControllerStatus from {s.where} since the command was sent "
                  f"({args.timeout:g} s); it was {was}")
            return 1
        assert ax.status is not None
        error(f"{refusal(cmd, ax.status, ax.status.rejected_total - before.rejected_total)} "
              f"(after {args.timeout:g} s; {s.where})")
        return 1
