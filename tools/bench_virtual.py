"""``otsm-bench --bus virtual``: the same three parts as threads on python-can's ``virtual`` bus.

python-can's virtual bus does not cross processes, so this mode runs the controller loop, the
plant loop and the recorder as threads of one process, each with its own bus object on one
virtual channel. Same cores, same loops, same trace format as the process bench; only the
transport (and the GIL) differ. Timing figures from this mode describe the host's Python, not a
CAN bus: the report says ``bus: virtual``.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import can


class _Stub:
    """What build_report needs of a child: a name and a log file (none in this mode)."""

    def __init__(self, name: str, log_path: Path) -> None:
        self.name = name
        self.log_path = log_path


def run_virtual(args: argparse.Namespace, scenario: Any, out: Path) -> dict[str, Any]:
    from otsm_rt import controller as ctl
    from otsm_rt.clock import MonotonicClock, PeriodicScheduler
    from otsm_rt.codec import MsgType
    from otsm_rt.log import configure, event, format_fields, get_logger
    from otsm_tools.bench import write_configs
    from otsm_tools.trace_record import BusSource, Recorder, load_config_file
    from plant_emulator import emulator as emu

    configure("warning")
    # Three 1 kHz loops share one GIL here: the default 5 ms switch interval would starve the
    # controller past its 3-period feedback timeout. 100 us keeps each loop within a period.
    sys.setswitchinterval(1e-4)
    channel = f"otsm-bench-{uuid.uuid4().hex[:8]}"
    cpath, ppath = write_configs(scenario, out, channel, "virtual")
    mcap = out / "run.mcap"
    errors: list[str] = []

    def bus() -> can.BusABC:
        return can.Bus(interface="virtual", channel=channel, receive_own_messages=False)

    rec_bus, ctl_bus, plant_bus = bus(), bus(), bus()
    plant_bus.set_filters([{"can_id": (scenario.plant.node_id << 5) | MsgType.FORCE_COMMAND,
                            "can_mask": 0x7FF}])
    recorder = Recorder(mcap, source=BusSource(rec_bus), interface="virtual", channel=channel,
                        configs=[load_config_file(cpath), load_config_file(ppath)],
                        meta={"scenario": scenario.name, "bench": "virtual"})
    core = ctl.ControllerCore(scenario.controller, auto_enable=True)
    plant = emu.EmulatorCore(scenario.plant)
    stop_ctl, stop_plant = threading.Event(), threading.Event()

    def guarded(name: str, fn: Any) -> Any:
        def body() -> None:
            try:
                fn()
            except Exception as exc:  # reported, never a silent thread death
                errors.append(f"{name} thread failed: {exc!r}")
        return threading.Thread(target=body, name=name, daemon=True)

    threads = {
        "recorder": guarded("recorder", recorder.run),
        "controller": guarded("controller", lambda: ctl.run(ctl_bus, core, stop=stop_ctl)),
        "plant": guarded("plant", lambda: emu.run(
            plant_bus, plant, PeriodicScheduler.from_period_s(scenario.plant.period_s,
                                                              MonotonicClock()),
            stop=stop_plant)),
    }
    threads["recorder"].start()
    recorder.ready.wait(10.0)
    threads["controller"].start()
    time.sleep(0.05)
    threads["plant"].start()
    time.sleep(args.duration)
    stop_ctl.set()
    threads["controller"].join(10.0)
    stop_plant.set()
    threads["plant"].join(10.0)
    for msg in plant.stop():  # final EmulatorStatus/EmulatorFaults, as the CLI sends them
        plant_bus.send(msg)
    time.sleep(0.05)
    recorder.stop("bench done")
    threads["recorder"].join(10.0)
    for b in (rec_bus, ctl_bus, plant_bus):
        b.shutdown()
    log = get_logger("otsm.bench")
    st = core.stats()
    lat = st.pop("latency_us")
    summ = plant.summary()
    (out / "controller.log").write_text(format_fields(
        "stats", cycles=st["cycles"], rejected=st["rejected_total"],
        latency_p50_us=lat["p50"], latency_p99_us=lat["p99"], latency_p999_us=lat["p999"],
        latency_max_us=lat["max_all"]) + "\n")
    (out / "plant.log").write_text(emu.format_stats(summ) + "\n")
    event(log, "bench_virtual_done", ticks=summ.get("ticks"))
    return {"children": [_Stub("controller", out / "controller.log"),
                         _Stub("plant", out / "plant.log")],
            "mcap": mcap, "errors": errors}
