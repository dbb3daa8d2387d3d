"""``otsm-bench --bus virtual``: the same three parts as threads on python-can's ``virtual`` bus.

python-can's virtual bus does not cross processes, so this mode runs the controller loop, the
plant loop and the recorder as threads of one process, each with its own bus object on one
virtual channel. Same cores, same loops, same configuration (``--set``, ``--controller-arg``,
``--plant-arg``), same trace format as the process bench; only the transport (and the GIL)
differ. Timing figures from this mode describe the host's Python, not a CAN bus: the report says
``bus: virtual``.

Watchdogs: three 1 kHz loops share one GIL, so on a loaded host a loop now and then waits
several milliseconds for it. The controller's feedback timeout and the plant's command timeout
(3 periods by default) would then trip on the *host's* scheduling, latch FEEDBACK_TIMEOUT and
leave a run that says nothing about the control loop. So by default both are relaxed here to
:data:`RELAXED_TIMEOUT_S` (still a watchdog: a dead thread is caught within it). The report
lists every relaxed key under ``relaxed_timeouts`` and counts, in ``bus_gaps``, the gaps that
exceeded the configured timeouts -- how often the strict watchdogs would have tripped.
``--strict-timeouts`` (or an explicit ``--set`` of the key) keeps the configured values; a
fault that latches anyway fails the run and is named in the report.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import threading
import time
import uuid
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import can

#: Watchdog timeouts in this mode unless --strict-timeouts: long enough for GIL waits on a busy
#: host (measured on the 2-core dev host: gaps up to ~10 ms under load), short enough to catch a
#: dead loop thread.
RELAXED_TIMEOUT_S = 0.1
WHY_RELAXED = "virtual bus: three 1 kHz loops share one GIL; --strict-timeouts keeps it"
JOIN_TIMEOUT_S = 10.0


class _Stub:
    """What build_report needs of a child: a name and a log file."""

    def __init__(self, name: str, log_path: Path) -> None:
        self.name = name
        self.log_path = log_path


def _explicit(key: str, overrides: Iterable[str]) -> bool:
    """True when an override sets *key* (``controller.watchdog.x`` / ``watchdog.x`` / ...)."""
    short = key.split(".", 1)[1]
    for o in overrides:
        k = str(o).partition("=")[0].strip()
        if k in (key, short):
            return True
    return False


def relax_timeouts(args: argparse.Namespace, ccfg: Any, pcfg: Any,
                   why: str = WHY_RELAXED) -> tuple[Any, Any, dict]:
    """The configs with both watchdog timeouts raised to RELAXED_TIMEOUT_S, and what changed.

    Kept as configured with ``--strict-timeouts``, when the key was set explicitly (``--set``
    or a child's ``--set``), or when it is already at least that long.
    """
    from otsm_tools.bench.cli import COMMAND_TIMEOUT_KEY, FEEDBACK_TIMEOUT_KEY

    relaxed: dict[str, Any] = {}
    if args.strict_timeouts:
        return ccfg, pcfg, relaxed
    ctl_sets = [*args.set, *_child_sets(args.controller_arg)]
    plant_sets = [*args.set, *_child_sets(args.plant_arg)]
    want = RELAXED_TIMEOUT_S / ccfg.period_s
    have = ccfg.watchdog.feedback_timeout_periods
    if have < want and not _explicit(FEEDBACK_TIMEOUT_KEY, ctl_sets):
        # the feedback age bound goes with it: a loop that wakes tens of ms late would find
        # every frame stale (FEEDBACK_STALE) long before its feedback timeout
        age = max(ccfg.watchdog.max_feedback_age_periods, want)
        ccfg = dataclasses.replace(ccfg, watchdog=dataclasses.replace(
            ccfg.watchdog, feedback_timeout_periods=want, max_feedback_age_periods=age))
        relaxed[FEEDBACK_TIMEOUT_KEY] = {"configured": have, "used": want, "why": why,
                                         "max_feedback_age_periods": age}
    want = RELAXED_TIMEOUT_S / pcfg.period_s
    have = pcfg.command_timeout_periods
    if have < want and not _explicit(COMMAND_TIMEOUT_KEY, plant_sets):
        # the drive's stale-answer bound goes with it (16: off -- a 4-bit Answers counter
        # cannot name an older sample), else a late answer on a slow host is refused
        stale = max(pcfg.stale_command_periods, 16.0)
        pcfg = dataclasses.replace(pcfg, command_timeout_periods=want,
                                   stale_command_periods=stale)
        relaxed[COMMAND_TIMEOUT_KEY] = {"configured": have, "used": want, "why": why,
                                        "stale_command_periods": stale}
    return ccfg, pcfg, relaxed


def _child_sets(child_args: Iterable[str]) -> list[str]:
    """The KEY=VALUE of ``--set`` inside --controller-arg/--plant-arg (both spellings)."""
    out: list[str] = []
    items = list(child_args)
    for i, a in enumerate(items):
        if a.startswith("--set="):
            out.append(a[len("--set="):])
        elif a == "--set" and i + 1 < len(items):
            out.append(items[i + 1])
    return [o[len("plant."):] if o.startswith("plant.") else o for o in out]


def _write_config(cfg: Any, path: Path, channel: str) -> None:
    """The configuration this mode really runs with, for the run dir and the trace."""
    import yaml

    from otsm_rt.config import to_dict

    d = to_dict(cfg)
    d["bus"] = {**(d.get("bus") or {}), "interface": "virtual", "channel": channel}
    path.write_text(yaml.safe_dump(d, sort_keys=False))


@contextmanager
def _thread_logs(out: Path) -> Iterator[dict[str, Path]]:
    """Each loop's log lines into its own file in the run dir, as the processes' logs are.

    The thread logs would otherwise interleave on the bench's terminal; the report names the
    files and quotes what matters (faults)."""
    from otsm_rt.log import PlainFormatter

    paths = {"controller": out / "controller.log", "plant": out / "plant.log"}
    loggers = {"controller": "otsm.controller", "plant": "otsm.plant"}
    saved: list[tuple[logging.Logger, bool, int, logging.Handler]] = []
    try:
        for name, logger_name in loggers.items():
            lg = logging.getLogger(logger_name)
            h = logging.FileHandler(paths[name], mode="w", encoding="utf-8")
            h.setFormatter(PlainFormatter())
            saved.append((lg, lg.propagate, lg.level, h))
            lg.addHandler(h)
            lg.propagate = False
            lg.setLevel(logging.INFO)
        yield paths
    finally:
        for lg, propagate, level, h in saved:
            lg.removeHandler(h)
            h.close()
            lg.propagate = propagate
            lg.setLevel(level)


def run_virtual(args: argparse.Namespace, scenario: Any, out: Path) -> dict[str, Any]:
    from otsm_rt import controller as ctl
    from otsm_rt.clock import MonotonicClock, PeriodicScheduler
    from otsm_rt.log import format_fields
    from otsm_rt.stats import format_id_counts
    from otsm_tools.bench.cli import child_configs, write_configs
    from otsm_tools.trace.record import BusSource, Recorder, load_config_file
    from plant_emulator import emulator as emu

    channel = f"otsm-bench-{uuid.uuid4().hex[:8]}"
    cpath, ppath = write_configs(scenario, out, channel, "virtual")
    ccfg, pcfg = child_configs(args, cpath, ppath)
    ccfg, pcfg, relaxed = relax_timeouts(args, ccfg, pcfg)
    _write_config(ccfg, cpath, channel)
    _write_config(pcfg, ppath, channel)
    mcap = out / "run.mcap"
    errors: list[str] = []

    def bus() -> can.BusABC:
        return can.Bus(interface="virtual", channel=channel, receive_own_messages=False)

    # Three 1 kHz loops share one GIL here: the default 5 ms switch interval would starve a
    # loop for several periods. 100 us keeps each loop within a period most of the time.
    switch = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)
    rec_bus, ctl_bus, plant_bus = bus(), bus(), bus()
    try:
        with _thread_logs(out) as logs:
            # No bus filter for the plant: python-can's software filter makes recv(timeout=0)
            # return None at the first frame of another id, which would end the emulator's
            # non-blocking drain early and leave a command queued behind a status frame for a
            # period (plant_emulator.cli does the same). The core ignores other ids itself.
            recorder = Recorder(mcap, source=BusSource(rec_bus), interface="virtual",
                                channel=channel,
                                configs=[load_config_file(cpath), load_config_file(ppath)],
                                meta={"scenario": scenario.name, "bench": "virtual"})
            core = ctl.ControllerCore(ccfg, auto_enable=True)
            plant = emu.EmulatorCore(pcfg)
            stop_ctl, stop_plant = threading.Event(), threading.Event()

            def guarded(name: str, fn: Any) -> threading.Thread:
                def body() -> None:
                    try:
                        fn()
                    except Exception as exc:  # reported, never a silent thread death
                        errors.append(f"{name} thread failed: {exc!r}")
                return threading.Thread(target=body, name=name, daemon=True)

            threads = {
                "recorder": guarded("recorder", recorder.run),
                "controller": guarded("controller",
                                      lambda: ctl.run(ctl_bus, core, stop=stop_ctl)),
                "plant": guarded("plant", lambda: emu.run(
                    plant_bus, plant, PeriodicScheduler.from_period_s(pcfg.period_s,
                                                                      MonotonicClock()),
                    stop=stop_plant)),
            }
            threads["recorder"].start()
            try:
                if not recorder.ready.wait(JOIN_TIMEOUT_S):
                    errors.append("recorder thread did not become ready")
                threads["controller"].start()
                time.sleep(0.05)
                threads["plant"].start()
                time.sleep(args.duration)
            finally:  # also on Ctrl-C: the same order as the process bench, controller first
                stop_ctl.set()
                if threads["controller"].is_alive():
                    threads["controller"].join(JOIN_TIMEOUT_S)
                stop_plant.set()
                if threads["plant"].is_alive():
                    threads["plant"].join(JOIN_TIMEOUT_S)
                for msg in plant.stop():  # final EmulatorStatus/EmulatorFaults, as the CLI does
                    plant_bus.send(msg)
                time.sleep(0.05)
                recorder.stop("bench done")
                threads["recorder"].join(JOIN_TIMEOUT_S)
            for name, t in threads.items():
                if t.is_alive():
                    errors.append(f"{name} thread did not stop within {JOIN_TIMEOUT_S:g} s")
    finally:
        for b in (rec_bus, ctl_bus, plant_bus):
            b.shutdown()
        sys.setswitchinterval(switch)
    st = core.stats()
    lat = st.pop("latency_us")
    summ = plant.summary()
    # The same final stats lines the processes print (build_report reads them).
    with logs["controller"].open("a") as fh:
        fh.write(format_fields(
            "stats", cycles=st["cycles"], commands=st["commands"],
            safe_commands=st["safe_commands"], rejected=st["rejected_total"],
            rejected_by_reason=",".join(f"{k}:{v}" for k, v in
                                        st["rejected_by_reason"].items()) or "none",
            lost_frames=st["lost_frames"], faults=st["faults"], state=st["state"],
            frames_sent=format_id_counts(core.sent_by_id),
            latency_p50_us=lat["p50"], latency_p99_us=lat["p99"],
            latency_p999_us=lat["p999"], latency_max_us=lat["max_all"]) + "\n")
    with logs["plant"].open("a") as fh:
        fh.write(emu.format_stats(summ) + "\n")
    return {"children": [_Stub("controller", logs["controller"]),
                         _Stub("plant", logs["plant"])],
            "mcap": mcap, "errors": errors, "configs": (ccfg, pcfg),
            "relaxed_timeouts": relaxed}
