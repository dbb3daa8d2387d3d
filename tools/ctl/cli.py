"""``otsm-ctl``: operate one axis (or watch them all) from the shell.

Subcommands (``otsm-ctl <cmd> --help``; every one takes ``--interface/--channel``, ``--config``
and, but for ``watch``, ``--node``):

* ``status [--json] [--watch]``  state, faults, regime, position, set point, latency, rejects;
* ``enable`` / ``disable`` / ``clear`` / ``stop``  a Control command, confirmed on
  ControllerStatus within ``--timeout``;
* ``move POSITION [--velocity V] [--wait [--tolerance T] [--timeout S]]``  a Setpoint;
* ``watch [--once]``  a live table of every axis on the bus.

Frames are built by :mod:`otsm_tools.ctl.axis` with :mod:`otsm_rt.codec` (CRC, data id, alive
counter), sent and received by :mod:`otsm_tools.ctl.link`. Exit status: 0 done, 1 the axis did
not do it (the message says why), 2 bad usage, configuration or bus, 130 interrupted.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from otsm_tools.ctl import lifecycle, move, status, watch
from otsm_tools.ctl.session import PROG, UsageError, error, summary


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=summary(__doc__),
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="Bus: --interface/--channel > $CAN_INTERFACE/"
                                "$CAN_CHANNEL > the config's bus: section > python-can's "
                                "config.")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="command")
    status.add_subparser(sub)
    lifecycle.add_subparsers(sub)
    move.add_subparser(sub)
    watch.add_subparser(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except UsageError as exc:
        error(str(exc))
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
