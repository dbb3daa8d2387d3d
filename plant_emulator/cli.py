"""``otsm-plant``: the plant emulator as a process on the CAN bus (a systemd ``Type=notify`` unit).

Configuration sources, and how ``--scenario`` merges with ``--config``:

* ``--config FILE`` (plant.yaml layout) is always read. Without ``--scenario`` it is the whole
  configuration.
* ``--scenario NAME|PATH`` supplies the *experiment*: the ``plant:`` section's
  :data:`SCENARIO_FIELDS` -- mass, force_bound, initial state, integrator, perturbation terms,
  allow_unbounded_perturbation, encoder, period and seed (so the run is the discretisation and
  the random realisation ``otsm-sim`` uses for the same scenario). ``--config`` supplies the
  *deployment*: axis.node_id, command_timeout_periods, status_rate_hz, debug_frames, faults,
  bus and realtime. The merged configuration is validated again as a whole.
* ``--set KEY=VALUE`` takes plant.yaml keys (a ``plant.`` prefix is accepted and ignored). With
  ``--scenario`` a key of the experiment goes to the scenario, any other to ``--config``;
  ``controller.*`` keys go to the scenario (they take part in its validation only).
* ``--period-us`` overrides the period wherever it comes from; the fault flags override single
  keys of ``faults`` (``--silent-at`` without ``--silent-for``: silent for the rest of the run).

The process steps (configuration before the bus, real time, signals, sd_notify, exit codes) are
:class:`otsm_rt.daemon.Daemon`'s; :class:`PlantDaemon` adds the emulator's core and loop.

Exit status: 0 after ``--duration`` or SIGTERM/SIGINT, with one final stats line on stdout
(``event=stats ticks=... missed_periods=... lateness_p50_us=...``); 2 for a bad configuration or
command line (the message names the file and key, or the flag) and when the bus cannot be opened.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
from collections.abc import Sequence
from typing import Any

from otsm_rt import log as olog
from otsm_rt.config import ConfigError, PlantConfig, load_plant_config, load_scenario
from otsm_rt.daemon import EXIT_OK, Daemon

PROG = "otsm-plant"

#: PlantConfig fields taken from the scenario's ``plant:`` section when ``--scenario`` is given.
SCENARIO_FIELDS = (
    "mass",
    "force_bound",
    "initial_position",
    "initial_velocity",
    "integrator",
    "perturbations",
    "allow_unbounded_perturbation",
    "encoder",
    "period_s",
    "seed",
)
#: The same, as plant.yaml top-level keys (for routing ``--set``).
SCENARIO_KEYS = ("mass", "force_bound", "initial", "integrator", "perturbation",
                 "allow_unbounded_perturbation", "encoder", "period_us", "seed")
_SCENARIO_ONLY = ("controller", "name", "description", "duration_s")
#: plant.yaml keys of the PlantConfig fields, for error messages after the merge.
_YAML_KEY = {"period_s": "period_us", "initial_position": "initial.position",
             "initial_velocity": "initial.velocity", "perturbations": "perturbation",
             "node_id": "axis.node_id"}
_CLI = "<command line>"

#: Largest lateness ring the CLI allocates for a --duration run (8 B per sample: 32 MiB).
MAX_RING = 1 << 22


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Plant emulator m*x'' = u + xi on the CAN bus: absolute-deadline ticks, "
                    "Encoder frames out, ForceCommand in, command timeout, fault injection.")
    p.add_argument("--config", required=True, metavar="FILE", help="plant YAML file")
    p.add_argument("--scenario", metavar="NAME|PATH",
                   help="take the plant physics from a scenario (friction, harmonic, binary, "
                        "none, or a file); --config supplies bus, realtime, faults")
    p.add_argument("--channel", help="CAN channel (over $CAN_CHANNEL and bus.channel)")
    p.add_argument("--interface", help="python-can interface, e.g. socketcan, virtual")
    p.add_argument("--period-us", type=float, metavar="US", help="tick period in microseconds")
    p.add_argument("--duration", type=float, metavar="S",
                   help="stop cleanly after S seconds of ticks (default: run until SIGTERM)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a plant.yaml key, e.g. --set faults.drop_fraction=0.1")
    f = p.add_argument_group("fault injection (override the faults section)")
    f.add_argument("--drop", type=float, metavar="F", help="drop this fraction of Encoder frames")
    f.add_argument("--delay", type=int, metavar="N", help="send Encoder frames N periods late")
    f.add_argument("--corrupt-crc", type=float, metavar="F",
                   help="corrupt the CRC of this fraction of Encoder frames")
    f.add_argument("--repeat-counter", type=float, metavar="F",
                   help="repeat the previous alive counter in this fraction of Encoder frames")
    f.add_argument("--silent-at", type=float, metavar="S",
                   help="stop transmitting S seconds after the first tick")
    f.add_argument("--silent-for", type=float, metavar="T",
                   help="... for T seconds (default: for the rest of the run)")
    f.add_argument("--flood-rate", type=float, metavar="HZ",
                   help="flood the bus with frames of faults.flood_id at HZ")
    f.add_argument("--flood-id", type=lambda s: int(s, 0), metavar="ID",
                   help="11-bit id of the flood frames (default 0x7FF)")
    f.add_argument("--ignore-commands", action="store_true",
                   help="discard every ForceCommand (the command timeout then applies u = 0)")
    p.add_argument("--no-rt", action="store_true",
                   help="skip the real-time setup (SCHED_FIFO, mlockall, affinity, gc freeze)")
    p.add_argument("--log-level", default=os.environ.get("OTSM_LOG_LEVEL", "info"),
                   help="debug, info, warning, error (default: info)")
    return p


# ----------------------------------------------------------------------------------------------
def _route_overrides(overrides: Sequence[str], scenario: bool) -> tuple[list[str], list[str]]:
    """Split ``--set`` into (config file overrides, scenario overrides)."""
    to_cfg: list[str] = []
    to_scn: list[str] = []
    for o in overrides:
        text = str(o).strip()
        if text.startswith("plant."):
            text = text[len("plant."):]
        head = text.partition("=")[0].strip().split(".", 1)[0]
        if scenario and head in SCENARIO_KEYS:
            to_scn.append("plant." + text)
        elif scenario and head in _SCENARIO_ONLY:
            to_scn.append(text)
        else:
            to_cfg.append(text)
    return to_cfg, to_scn


def _replace(cfg: Any, file: str | None, key_prefix: str, key_map: dict[str, str],
             **changes: Any) -> Any:
    """``dataclasses.replace`` that re-validates and re-keys errors to *file* / YAML key."""
    try:
        return dataclasses.replace(cfg, **changes)
    except ConfigError as e:
        k = e.key
        head, _, rest = k.partition(".")
        k = key_map.get(head, head) + ("." + rest if rest else "")
        raise ConfigError(file, f"{key_prefix}{k}", e.message) from None


_FAULT_FLAGS = {
    "drop_fraction": "--drop",
    "delay_periods": "--delay",
    "corrupt_crc_fraction": "--corrupt-crc",
    "repeat_counter_fraction": "--repeat-counter",
    "silent_at_s": "--silent-at",
    "silent_for_s": "--silent-for",
    "flood_rate_hz": "--flood-rate",
    "flood_id": "--flood-id",
    "ignore_commands": "--ignore-commands",
}


def _fault_changes(args: argparse.Namespace) -> dict[str, Any]:
    ch: dict[str, Any] = {}
    for name, value in (("drop_fraction", args.drop), ("delay_periods", args.delay),
                        ("corrupt_crc_fraction", args.corrupt_crc),
                        ("repeat_counter_fraction", args.repeat_counter),
                        ("silent_at_s", args.silent_at), ("silent_for_s", args.silent_for),
                        ("flood_rate_hz", args.flood_rate), ("flood_id", args.flood_id)):
        if value is not None:
            ch[name] = value
    if args.ignore_commands:
        ch["ignore_commands"] = True
    if args.silent_for is not None and args.silent_at is None:
        raise ConfigError(_CLI, "--silent-for", "needs --silent-at (when the silence starts)")
    return ch


def build_config(args: argparse.Namespace) -> tuple[PlantConfig, str | None]:
    """The effective PlantConfig from --config, --scenario, --set and the flags (see module doc).

    Returns ``(config, scenario name or None)``. Raises ConfigError naming file and key (or the
    command-line flag).
    """
    cfg_ovr, scn_ovr = _route_overrides(args.set, args.scenario is not None)
    if args.period_us is not None:
        if not (math.isfinite(args.period_us) and args.period_us > 0):
            raise ConfigError(_CLI, "--period-us", f"must be > 0, got {args.period_us:g}")
        spec = f"period_us={args.period_us!r}"
        (scn_ovr if args.scenario is not None else cfg_ovr).append(
            ("plant." + spec) if args.scenario is not None else spec)
    cfg = load_plant_config(args.config, cfg_ovr)
    name = None
    if args.scenario is not None:
        sc = load_scenario(args.scenario, scn_ovr)
        name = sc.name
        physics = {f: getattr(sc.plant, f) for f in SCENARIO_FIELDS}
        cfg = _replace(cfg, cfg.source, "", _YAML_KEY, **physics,
                       source=f"{cfg.source} + scenario {sc.source}")
    changes = _fault_changes(args)
    if changes:
        try:
            faults = dataclasses.replace(cfg.faults, **changes)
        except ConfigError as e:
            flag = _FAULT_FLAGS.get(e.key.partition(".")[0], e.key)
            raise ConfigError(_CLI, flag, e.message) from None
        cfg = dataclasses.replace(cfg, faults=faults)
    if args.no_rt:
        cfg = dataclasses.replace(cfg, realtime=dataclasses.replace(cfg.realtime, enabled=False))
    return cfg, name


# ----------------------------------------------------------------------------------------------
class PlantDaemon(Daemon):
    """``otsm-plant`` on the daemon skeleton (:class:`otsm_rt.daemon.Daemon`)."""

    prog = PROG
    logger_name = "otsm.plant"
    cfg: PlantConfig
    scenario: str | None = None
    core: Any = None  # plant_emulator.emulator.EmulatorCore

    def build_parser(self) -> argparse.ArgumentParser:
        return build_parser()

    def load_config(self, args: argparse.Namespace) -> PlantConfig:
        cfg, self.scenario = build_config(args)
        return cfg

    def _kernel_filters(self) -> bool:
        # Kernel filters only where the kernel filters (SocketCAN): python-can's software filter
        # makes recv(timeout=0) return None at the first non-matching frame, which would end the
        # non-blocking drain early. The core ignores other ids itself.
        return self.spec.interface == "socketcan"

    def bus_options(self) -> dict[str, Any]:
        from otsm_rt.codec import MsgType

        kernel = self._kernel_filters()
        return {"node_id": self.cfg.node_id if kernel else None,
                "filter_types": (MsgType.FORCE_COMMAND,) if kernel else None}

    def bus_fields(self) -> dict[str, Any]:
        return {"kernel_filters": self._kernel_filters()}

    def prepare(self) -> None:
        from plant_emulator.emulator import DEFAULT_RING, EmulatorCore  # numpy: before real time

        cfg, args = self.cfg, self.args
        ring = DEFAULT_RING
        if args.duration is not None:
            ring = min(MAX_RING, max(ring, math.ceil(args.duration / cfg.period_s) + 1))
        self.core = EmulatorCore(cfg, ring_capacity=ring)

    def serve(self) -> int:
        from otsm_rt.clock import MonotonicClock, PeriodicScheduler
        from plant_emulator.emulator import run

        cfg, core = self.cfg, self.core
        faults = {k: v for k, v in dataclasses.asdict(cfg.faults).items()
                  if v not in (0, 0.0, False, None) and k != "flood_id"}
        olog.event(self.log, "start", node_id=cfg.node_id,
                   period_us=round(cfg.period_s * 1e6, 3), scenario=self.scenario,
                   config=cfg.source, integrator=cfg.integrator,
                   perturbation=core.perturbation.name, seed=cfg.seed,
                   command_timeout_periods=cfg.command_timeout_periods,
                   sched=self.realtime.sched if self.realtime else "unchanged",
                   faults=",".join(f"{k}={v}" for k, v in faults.items()) or "none")
        self.notifier.ready(f"running node={cfg.node_id} period_us={cfg.period_s * 1e6:g} "
                            f"scenario={self.scenario or '-'}")
        # the grid starts one period from now: after the gc freeze, not before it
        scheduler = PeriodicScheduler.from_period_s(cfg.period_s, MonotonicClock())
        run(self.bus, self.core, scheduler, duration_s=self.args.duration, stop=self.stop,
            notifier=self.notifier)
        return EXIT_OK

    def finish(self) -> None:
        from otsm_rt.bus import send_final

        self.notifier.stopping()
        send_final(self.bus, self.core.stop())

    def report(self, usage: dict[str, Any]) -> None:
        from plant_emulator.emulator import format_stats

        summary = self.core.summary()
        summary.update(usage)
        print(format_stats(summary), flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``otsm-plant``: 0 = clean stop, 2 = bad config/flags or no bus."""
    return PlantDaemon().main(argv)


if __name__ == "__main__":
    sys.exit(main())
