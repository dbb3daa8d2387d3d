"""``python -m otsm_rt.pmqos``: hold a PM QoS CPU latency request until SIGTERM.

Why a separate process: the daemons hold ``/dev/cpu_dma_latency`` themselves
(``realtime.cpu_dma_latency_us``), but under the shipped units they run as a DynamicUser and the
device is root's (0600). ``otsm-cpu-latency.service`` runs this as root, with nothing else it
could do (no capabilities, no network, read-only file system), for as long as an axis unit
wants it (``StopWhenUnneeded=yes``). The kernel drops the request when the descriptor closes,
so a killed holder can never leave the machine pinned out of idle.

    python -m otsm_rt.pmqos [--us 0]

Exit status: 0 on SIGTERM/SIGINT; 1 when the request cannot be made (the message says why).
"""

from __future__ import annotations

import argparse
import errno
import os
import signal
import sys
import threading
from collections.abc import Sequence

from otsm_rt.log import configure, event, get_logger
from otsm_rt.rt import CPU_DMA_LATENCY, System
from otsm_rt.sdnotify import Notifier

_log = get_logger("otsm.pmqos")


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m otsm_rt.pmqos", description=__doc__.split("\n\n")[0])
    p.add_argument("--us", type=int, default=0,
                   help="the CPU latency bound to request, microseconds >= 0 [0]")
    args = p.parse_args(argv)
    configure("info")
    if args.us < 0:
        p.error(f"--us must be >= 0, got {args.us}")
    try:
        fd = System().hold_cpu_dma_latency(args.us)
    except OSError as exc:
        why = exc.strerror or str(exc)
        if exc.errno == errno.ENOENT:
            why += " (the kernel has no PM QoS device, e.g. no cpuidle)"
        elif exc.errno in (errno.EACCES, errno.EPERM):
            why += " (root only, or a unit's DeviceAllow=/dev/cpu_dma_latency w)"
        print(f"otsm_rt.pmqos: {CPU_DMA_LATENCY}: {why}", file=sys.stderr)
        return 1
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    notifier = Notifier(unset_environment=True)
    event(_log, "cpu_dma_latency_held", us=args.us, device=CPU_DMA_LATENCY, pid=os.getpid())
    notifier.ready(f"holding {CPU_DMA_LATENCY} at {args.us} us")
    while not stop.wait(3600.0):
        pass
    notifier.stopping("releasing the PM QoS request")
    os.close(fd)
    event(_log, "cpu_dma_latency_released", us=args.us)
    return 0


if __name__ == "__main__":
    sys.exit(main())
