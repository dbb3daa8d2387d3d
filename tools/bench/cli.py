"""``otsm-bench``: the HIL bench — plant emulator, controller and MCAP recorder on one CAN channel.

The three run as **separate processes** (the way they run on a real bench), each started with
its own sd_notify socket so the bench knows when each loop really runs. After the run the bench
stops them in the order a real stop happens (controller first: its last frame is the safe
command; then the plant; the recorder last, so it sees both), then reads the MCAP trace and
prints one report.

Where the bus comes from (``--bus``):
- ``auto`` (default): native SocketCAN when ``--channel`` (vcan0) is usable; else, when the kernel
  has no CAN at all, the bench re-runs itself inside a user-mode-Linux guest with vcan0 up
  (``tools/uml_run.py``) and says so;
- ``socketcan``: the channel as given, fail if unusable;
- ``uml``: always in the guest;
- ``virtual``: python-can's in-process ``virtual`` bus — the three run as threads of this
  process (python-can's virtual bus does not cross processes). For a quick look without vcan.
  The watchdog timeouts are relaxed there unless ``--strict-timeouts`` (see bench_virtual).
  They are relaxed the same way inside the UML guest (one CPU, slow system calls); natively they
  are always the configured ones. The report lists every relaxed key under ``relaxed_timeouts``
  and counts, in ``bus_gaps``, the gaps the strict watchdogs would have tripped on.

Several axes (``--axes N``): N plant emulators and N controllers, node ids 0..N-1, share the one
channel with one recorder. Each axis runs the same scenario unless ``--set axisK.KEY=VALUE``
overrides KEY for axis K only (e.g. ``--set axis2.plant.mass=0.2``); a plain ``--set KEY=VALUE``
applies to every axis. The report gives a verdict per axis (``axes`` in ``--json``), one overall
(every axis ok), and the bus load against a real classic-CAN wire at ``--bitrate``. A child that
dies fails its own axis only; the others run on (a dead recorder still ends the run).

Exit status: 0 clean run that settled (entered the band and stayed in it) with a complete
trace; 1 the run failed (a child died, a latched controller fault, no trace, an incomplete
trace, not settled or left the band again: the report says which); 2 bad command line, scenario or child
argument (refused before anything starts); 130/143 interrupted by SIGINT/SIGTERM (the children
are stopped in order first); 124 when the UML guest timed out.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from otsm_rt.log import parse_fields as parse_logfmt
from otsm_tools.bench.procs import Child, terminate_all, wait_ready

EXIT_OK = 0
EXIT_RUN_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143

WHY_GUEST = ("UML guest: one CPU with slow system calls stalls the loops for tens of ms under "
             "host load (correctness here, not timing); --strict-timeouts keeps it")

#: The wire the bus load is judged against (classic CAN), and the load the report warns above:
#: past ~70 % the lowest-priority frames of a classic bus start to wait for the wire.
DEFAULT_BITRATE = 1_000_000.0
BUS_LOAD_WARN_PERCENT = 70.0

#: ``--set axisK.KEY=VALUE``: KEY for axis K only.
AXIS_SET = re.compile(r"axis(\d+)\.(.+)", re.DOTALL)

#: The two watchdog keys ``--bus virtual`` may relax (dotted scenario keys, as in --set).
FEEDBACK_TIMEOUT_KEY = "controller.watchdog.feedback_timeout_periods"
COMMAND_TIMEOUT_KEY = "plant.command_timeout_periods"


def last_event(log_path: Path, name: str) -> dict[str, str]:
    """The fields of the last ``event=<name>`` line in a child's log (empty if none)."""
    found: dict[str, str] = {}
    try:
        lines = log_path.read_text(errors="replace").splitlines()
    except OSError:
        return found
    for line in lines:
        if f"event={name}" in line:
            fields = parse_logfmt(line[line.index("event=") :])
            if fields.get("event") == name:
                found = fields
    return found


def _num(v: str | None) -> float | None:
    if v is None or v in ("None", "null", ""):
        return None
    try:
        x = float(v)
    except ValueError:
        return None
    return x if math.isfinite(x) else None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="otsm-bench",
        description="Run plant emulator + controller + MCAP recorder on a CAN channel and report.",
    )
    p.add_argument("--scenario", default="friction",
                   help="scenario name (config/scenarios) or YAML path [friction]")
    p.add_argument("--duration", type=float, default=5.0, help="seconds of closed-loop run [5]")
    p.add_argument("--channel", default=os.environ.get("CAN_CHANNEL", "vcan0"),
                   help="CAN channel [vcan0]")
    p.add_argument("--bus", choices=["auto", "socketcan", "uml", "virtual"], default="auto",
                   help="where the bus comes from (see --help text above) [auto]")
    p.add_argument("--out", type=Path, default=None,
                   help="run directory for logs, MCAP and plots [out/bench-<time>]")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--no-plot", action="store_true", help="skip the PNG plots")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="scenario override, e.g. controller.law.alpha=0.5 (repeatable); "
                        "axisK.KEY=VALUE sets KEY for axis K only, e.g. axis2.plant.mass=0.2")
    p.add_argument("--axes", type=int, default=1, metavar="N",
                   help="axes on the bus: N plants + N controllers, node ids 0..N-1 [1]")
    p.add_argument("--bitrate", type=float, default=DEFAULT_BITRATE, metavar="BIT/S",
                   help="bit rate of the real classic-CAN wire the bus load is judged "
                        "against [1000000]")
    p.add_argument("--plant-arg", action="append", default=[], metavar="ARG",
                   help="extra argument for otsm-plant, e.g. --plant-arg=--drop=0.01")
    p.add_argument("--controller-arg", action="append", default=[], metavar="ARG",
                   help="extra argument for otsm-controller")
    p.add_argument("--tol", type=float, default=1e-2, help="settling tolerance on |x1| [1e-2]")
    p.add_argument("--ready-timeout", type=float, default=30.0,
                   help="seconds to wait for READY=1 from each process [30]")
    p.add_argument("--no-rt", action="store_true",
                   help="run controller and plant without SCHED_FIFO/mlockall (they request it "
                        "by default and fall back with a warning where it is not permitted)")
    p.add_argument("--strict-timeouts", action="store_true",
                   help="keep the configured watchdog timeouts on --bus virtual and in the UML "
                        "guest (by default both are relaxed to 0.1 s there, and the report says "
                        "so: three 1 kHz loops share one GIL, or one slow guest CPU)")
    p.add_argument("--uml-timeout", type=float, default=600.0, help=argparse.SUPPRESS)
    return p


class UsageError(ValueError):
    """A bad command line (exit 2): the message names the flag."""


def child_configs(args: argparse.Namespace, cpath: Path, ppath: Path) -> tuple[Any, Any]:
    """(ControllerConfig, PlantConfig) the children run with: the YAML files the bench wrote plus
    ``--controller-arg`` / ``--plant-arg``, resolved the way otsm-controller and otsm-plant do.

    Why here: a bad child argument must fail on the host with exit 2 before any guest boots or
    process starts (not as "plant did not become ready" later), and ``--bus virtual``, which runs
    the cores in threads, needs the same effective configuration the processes would use.
    """
    from otsm_rt import cli as controller_cli
    from otsm_rt.config import ConfigError, load_controller_config
    from plant_emulator import cli as plant_cli

    def parse(parser: argparse.ArgumentParser, flag: str, extra: list[str]) -> argparse.Namespace:
        try:
            return parser.parse_args(["--config", "-", *extra])
        except SystemExit:  # argparse printed "otsm-plant: error: ..." on stderr
            raise UsageError(f"{flag}: {' '.join(extra)}: not accepted by {parser.prog} "
                             "(its message is above)") from None

    cargs = parse(controller_cli.build_parser(), "--controller-arg", list(args.controller_arg))
    pargs = parse(plant_cli.build_parser(), "--plant-arg", list(args.plant_arg))
    pargs.config = str(ppath)
    try:
        ccfg = load_controller_config(cpath, cargs.set)
    except ConfigError as exc:
        raise UsageError(f"--controller-arg: {exc.key}: {exc.message}") from None
    try:
        pcfg, _ = plant_cli.build_config(pargs)
    except ConfigError as exc:
        raise UsageError(f"--plant-arg: {exc.key}: {exc.message}") from None
    return ccfg, pcfg


def axis_sets(sets: list[str], n: int) -> list[list[str]]:
    """Per axis, the ``--set`` overrides it runs with: the plain ones (every axis), then its own
    ``axisK.`` ones (prefix removed), in command-line order within each group."""
    common: list[str] = []
    own: list[list[str]] = [[] for _ in range(n)]
    for text in sets:
        m = AXIS_SET.fullmatch(text.strip())
        if m is None:
            common.append(text)
            continue
        k = int(m.group(1))
        if k >= n:
            raise UsageError(f"--set {text!r}: axis{k} does not exist (--axes {n}: axis0.."
                             f"axis{n - 1})")
        own[k].append(m.group(2))
    return [common + mine for mine in own]


def axis_scenarios(args: argparse.Namespace) -> list[Any]:
    """The scenario of each axis (``--set`` applied as :func:`axis_sets` says). With several
    axes, axis K gets node id K on both sides unless its own ``--set`` says otherwise; node ids
    must differ (two axes on one id would answer each other's frames)."""
    from otsm_rt.config import load_scenario

    n = args.axes
    scenarios = []
    for k, sets in enumerate(axis_sets(args.set, n)):
        ids = [] if n == 1 else [f"controller.axis.node_id={k}", f"plant.axis.node_id={k}"]
        scenarios.append(load_scenario(args.scenario, [*ids, *sets]))
    seen: dict[int, int] = {}
    for k, scn in enumerate(scenarios):
        nid = scn.controller.node_id
        if nid in seen:
            raise UsageError(f"--set: axis{k} and axis{seen[nid]} both use node id {nid}")
        seen[nid] = k
    return scenarios


def axis_args(args: argparse.Namespace, k: int) -> argparse.Namespace:
    """*args* as axis *k* sees them: ``set`` holds its own effective overrides."""
    return argparse.Namespace(**{**vars(args), "set": axis_sets(args.set, args.axes)[k]})


def _check_args(args: argparse.Namespace) -> None:
    if args.axes < 1:
        raise UsageError(f"--axes: must be at least 1, got {args.axes}")
    if not (math.isfinite(args.bitrate) and args.bitrate > 0):
        raise UsageError(f"--bitrate: must be a positive number, got {args.bitrate}")
    if args.axes > 1 and args.bus == "virtual":
        raise UsageError("--axes: --bus virtual runs one axis only (use SocketCAN or the "
                         "UML guest for several)")
    for flag, value in (("--duration", args.duration), ("--tol", args.tol),
                        ("--ready-timeout", args.ready_timeout)):
        if not (math.isfinite(value) and value > 0):
            raise UsageError(f"{flag}: must be a positive number, got {value}")


def _progress(enabled: bool, text: str) -> None:
    if enabled:
        sys.stderr.write("\r\033[K" + text)
        sys.stderr.flush()


def _say(text: str) -> None:
    sys.stderr.write(text + "\n")
    sys.stderr.flush()


def decide_bus(args: argparse.Namespace) -> tuple[str, str]:
    """Return (mode, why): mode is socketcan | uml | virtual."""
    if args.bus == "virtual":
        return "virtual", "asked for --bus virtual (in-process python-can virtual bus)"
    from otsm_tools.testbed.vcan import vcan_reason

    reason = vcan_reason(args.channel)
    if args.bus == "socketcan":
        if reason:
            raise SystemExit(f"otsm-bench: --bus socketcan: {args.channel} unusable: {reason}")
        return "socketcan", f"native SocketCAN on {args.channel}"
    if args.bus == "uml":
        return "uml", "asked for --bus uml"
    if reason is None:
        return "socketcan", f"native SocketCAN on {args.channel}"
    from otsm_tools.testbed.vcan import cmd_up, kernel_has_can

    if kernel_has_can() and args.channel.startswith("vcan"):
        # A normal Linux box: the kernel has CAN, vcan0 just is not up yet. Bring it up (root)
        # or print the sudo lines, rather than booting a guest the machine does not need.
        if cmd_up([args.channel]) == 0:
            return "socketcan", f"native SocketCAN on {args.channel} (brought up by otsm-vcan)"
        raise SystemExit(f"otsm-bench: {args.channel} is not up: run the commands above "
                         "(or `otsm-bench --bus uml` to use the user-mode-Linux guest)")
    return "uml", f"{args.channel} unusable here ({reason}); running inside a user-mode-Linux guest"


def run_in_uml(args: argparse.Namespace, argv: list[str], why: str) -> int:
    from otsm_tools.testbed.uml import GuestError, UmlError, UmlUnavailable, run_in_guest

    _say(f"otsm-bench: {why}")
    # The run dir must be a host directory the guest sees: the guest's /tmp, /run and /dev/shm
    # are its own tmpfs, so a run dir below them is created here and shared explicitly (else
    # the trace, logs and plots would vanish with the guest).
    out = make_run_dir(args)
    if out is None:
        return EXIT_USAGE
    inner = [sys.executable, "-m", "otsm_tools.bench", *argv, "--bus", "socketcan",
             "--out", str(out)]
    env = dict(os.environ)
    # The guest is recognised from its kernel anyway (machine_label); the label says so too.
    env["OTSM_BENCH_MACHINE"] = "UML guest"
    if sys.stderr.isatty() and not args.json:
        env["OTSM_BENCH_PROGRESS"] = "1"  # the guest's stderr is a pipe; the user's is a terminal
    try:
        return run_in_guest(inner, cwd=os.getcwd(), env=env, timeout=args.uml_timeout,
                            channels=[args.channel], shares=[str(out)])
    except (UmlUnavailable, GuestError) as exc:
        _say(f"otsm-bench: the user-mode-Linux guest could not run the bench: {exc}")
        return EXIT_RUN_FAILED
    except (UmlError, ValueError) as exc:  # an unshareable --out (all of /tmp), a bad channel
        _say(f"otsm-bench: {exc}")
        return EXIT_USAGE


class Terminated(KeyboardInterrupt):
    """SIGTERM during a run: unwinds like Ctrl-C, so every ``finally`` stops the children."""


def _raise_terminated(signum: int, frame: Any) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not cut the cleanup
    raise Terminated()


def _catch_sigterm() -> Any:
    """Install the SIGTERM handler (main thread only); return the previous one, or None."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, _raise_terminated)


def make_run_dir(args: argparse.Namespace) -> Path | None:
    """The absolute run dir (``--out`` or ``out/bench-<time>``), created; None (said) if not."""
    out = (args.out or default_out()).resolve()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        _say(f"otsm-bench: --out {out}: cannot create it: {exc.strerror or exc}")
        return None
    return out


def machine_label(mode: str) -> str:
    """``UML guest`` whenever this runs inside one (whoever booted it: the kernel says so),
    else ``host`` for --bus virtual and ``native`` for SocketCAN. OTSM_BENCH_MACHINE overrides
    (a label for figures measured on a named machine)."""
    from otsm_tools.testbed.machine import UML_GUEST, in_uml_guest

    forced = os.environ.get("OTSM_BENCH_MACHINE")
    if forced:
        return forced
    if in_uml_guest():
        return UML_GUEST
    return "host" if mode == "virtual" else "native"


def default_out() -> Path:
    return Path("out") / time.strftime("bench-%Y%m%d-%H%M%S")


def main(argv: list[str] | None = None) -> int:
    """0: clean run, settled; 1: the run failed (reported); 2: bad command line or scenario."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    # Validate everything on the host first: bad input fails fast, before any guest boots.
    import tempfile

    from otsm_rt.config import ConfigError

    try:
        _check_args(args)
        scenarios = axis_scenarios(args)
        scenario = scenarios[0]
        with tempfile.TemporaryDirectory(prefix="otsm-bench-") as tmp:
            for scn in scenarios:
                child_configs(args, *write_configs(scn, Path(tmp), args.channel, "socketcan"))
        mode, why = decide_bus(args)
    except (ConfigError, UsageError) as exc:
        _say(f"otsm-bench: {exc}")
        return EXIT_USAGE
    except SystemExit as exc:
        _say(str(exc))
        return EXIT_USAGE
    if mode == "uml":
        return run_in_uml(args, argv, why)
    machine = machine_label(mode)
    out = make_run_dir(args)
    if out is None:
        return EXIT_USAGE
    if not args.json:
        _say(f"otsm-bench: {why}; machine: {machine}; run dir {out}")
    # SIGTERM (a CI timeout, systemd, kill) must stop the children like Ctrl-C does: they run
    # in their own sessions, so without this they would outlive the bench, still on the bus.
    previous = _catch_sigterm()
    try:
        if mode == "virtual":
            from otsm_tools.bench.virtual import run_virtual

            run = run_virtual(args, scenario, out)
        else:
            from otsm_tools.testbed.machine import UML_GUEST

            guest = machine == UML_GUEST
            several = {"scenarios": scenarios} if len(scenarios) > 1 else {}
            run = run_processes(args, scenario, out, relax=WHY_GUEST if guest else None,
                                **several)
    except KeyboardInterrupt as exc:  # the children were stopped in order on the way out
        _say(f"\notsm-bench: {'terminated' if isinstance(exc, Terminated) else 'interrupted'}"
             f"; partial run in {out}")
        return EXIT_TERMINATED if isinstance(exc, Terminated) else EXIT_INTERRUPTED
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    report = (axes_report(args, scenarios, out, run, mode, machine) if args.axes > 1
              else build_report(args, scenario, out, run, mode, machine))
    if args.json:
        print(json.dumps(report, sort_keys=False))
    else:
        print(format_axes_report(report) if args.axes > 1 else format_report(report))
    return EXIT_OK if report["ok"] else EXIT_RUN_FAILED


# ----------------------------------------------------------------------------------- processes


def write_configs(scenario: Any, out: Path, channel: str, interface: str,
                  tag: str = "") -> tuple[Path, Path]:
    """Write the scenario's controller and plant sections as standalone YAML files for the
    children (``controller<tag>.yaml``, ``plant<tag>.yaml``: *tag* is the axis with several)."""
    import yaml

    from otsm_rt.config import to_dict

    ctrl = to_dict(scenario.controller)
    plant = to_dict(scenario.plant)
    for section in (ctrl, plant):
        section["bus"] = {**(section.get("bus") or {}), "interface": interface, "channel": channel}
    cpath = out / f"controller{tag}.yaml"
    ppath = out / f"plant{tag}.yaml"
    cpath.write_text(yaml.safe_dump(ctrl, sort_keys=False))
    ppath.write_text(yaml.safe_dump(plant, sort_keys=False))
    return cpath, ppath


def axis_tag(k: int, n: int) -> str:
    """The suffix of axis *k*'s child names and files: none for a single axis (``plant``),
    the axis number with several (``plant2``)."""
    return "" if n == 1 else str(k)


def bench_priorities(ccfg: Any, pcfg: Any) -> dict[str, Any]:
    """SCHED_FIFO priorities of the bench's loops: the controller strictly above the plant.

    Why: on a real axis the drive and the controller do not share a CPU; in a one-CPU guest a
    controller at the plant's priority waits for the plant's whole tick before it may answer
    the frame that tick sent, which measures the scheduler, not the controller. So the
    controller runs at least one above the plant (raised here when its config says otherwise).
    """
    c, pl = int(ccfg.realtime.priority), int(pcfg.realtime.priority)
    return {"controller": max(c, pl + 1), "plant": pl,
            "why": "controller above the plant: on one CPU it must not wait for the plant's tick"}


def role(child_name: str) -> str:
    """``plant`` / ``controller`` / ``recorder`` of a child name (``plant2`` -> ``plant``)."""
    return child_name.rstrip("0123456789")


def _relax_args(args: argparse.Namespace, relax: str | None, configs: tuple[Any, Any]
                ) -> tuple[tuple[Any, Any], dict[str, Any], list[str], list[str]]:
    """(configs, relaxed, extra controller args, extra plant args) of one axis under *relax*."""
    from otsm_tools.bench.virtual import relax_timeouts

    relaxed: dict[str, Any] = {}
    extra_c: list[str] = []
    extra_p: list[str] = []
    if relax is not None:
        ccfg, pcfg, relaxed = relax_timeouts(args, *configs, why=relax)
        configs = (ccfg, pcfg)
        if FEEDBACK_TIMEOUT_KEY in relaxed:
            extra_c = ["--set", "watchdog.feedback_timeout_periods="
                       f"{ccfg.watchdog.feedback_timeout_periods!r}",
                       "--set", "watchdog.max_feedback_age_periods="
                       f"{ccfg.watchdog.max_feedback_age_periods!r}"]
        if COMMAND_TIMEOUT_KEY in relaxed:
            extra_p = ["--set", f"command_timeout_periods={pcfg.command_timeout_periods!r}",
                       "--set", f"stale_command_periods={pcfg.stale_command_periods!r}"]
    return configs, relaxed, extra_c, extra_p


def run_processes(args: argparse.Namespace, scenario: Any, out: Path,
                  relax: str | None = None, scenarios: list[Any] | None = None
                  ) -> dict[str, Any]:
    """Start recorder, controllers, plants; run; stop in order; return what happened.

    *scenarios* holds one scenario per axis (default: ``[scenario]``). *relax* (a reason)
    raises both watchdog timeouts as ``--bus virtual`` does — used in the UML guest, whose one
    CPU stalls for tens of ms under host load — and the report lists it. With several axes a
    child that dies fails its axis only (``axes[k]["errors"]``); the others run on.
    """
    scenarios = scenarios or [scenario]
    n = len(scenarios)
    mcap = out / "run.mcap"
    py = sys.executable
    rt = ["--no-rt"] if args.no_rt else []
    axes: list[dict[str, Any]] = []
    paths: list[str] = []
    for k, scn in enumerate(scenarios):
        tag = axis_tag(k, n)
        cpath, ppath = write_configs(scn, out, args.channel, "socketcan", tag)
        paths += ["--config", str(cpath), "--config", str(ppath)]
        a_args = axis_args(args, k) if n > 1 else args
        configs, relaxed, extra_c, extra_p = _relax_args(a_args, relax,
                                                         child_configs(args, cpath, ppath))
        prio = bench_priorities(*configs)
        if prio["controller"] != configs[0].realtime.priority:
            extra_c += ["--set", f"realtime.priority={prio['controller']}"]
        controller = Child(f"controller{tag}", [
            py, "-m", "otsm_rt.cli", "--config", str(cpath), "--interface", "socketcan",
            "--channel", args.channel, "--auto-enable", *rt, *args.controller_arg, *extra_c],
            out)
        plant = Child(f"plant{tag}", [
            py, "-m", "plant_emulator", "--config", str(ppath), "--interface", "socketcan",
            "--channel", args.channel, *rt, *args.plant_arg, *extra_p], out)
        axes.append({"node_id": scn.controller.node_id, "controller": controller, "plant": plant,
                     "configs": configs, "relaxed_timeouts": relaxed, "errors": []})
    # The recorder runs at SCHED_FIFO just below the loops (its default from these configs),
    # or at the normal policy with --no-rt like them.
    recorder = Child("recorder", [py, "-m", "otsm_tools.trace", "record", "--interface",
                                  "socketcan", "--channel", args.channel, "--out", str(mcap),
                                  *paths, "--meta", f"scenario={scenario.name}", *rt], out)
    children = [recorder] + [a[r] for a in axes for r in ("controller", "plant")]
    axis_of = {a[r].name: a for a in axes for r in ("controller", "plant")}
    tty = (sys.stderr.isatty() or os.environ.get("OTSM_BENCH_PROGRESS") == "1") and not args.json
    result: dict[str, Any] = {"children": children, "mcap": mcap, "errors": [],
                              "configs": axes[0]["configs"],
                              "relaxed_timeouts": axes[0]["relaxed_timeouts"], "axes": axes,
                              "priorities": {**prio, "rt": not args.no_rt}}

    def fail(c: Child, text: str) -> None:
        """A single axis' or the recorder's failure goes to the run; with several axes an
        axis child's failure goes to its axis."""
        (axis_of[c.name]["errors"] if n > 1 and c.name in axis_of else result["errors"]).append(
            text)

    died: set[str] = set()
    try:
        # The recorder first and alone: everything the controllers and the plants send is then
        # sent while it records (the trace cross-check relies on it); the controllers next
        # (together), so each loop sees its plant's first frame; the plants last.
        bad = None
        for group in ([recorder], [a["controller"] for a in axes], [a["plant"] for a in axes]):
            for c in group:
                c.start()
            bad = wait_ready(group, args.ready_timeout)
            if bad is not None:
                break
        if bad is not None:
            result["errors"].append(
                f"{bad.name} did not become ready (exit {bad.proc.poll() if bad.proc else None}):"
                f"\n{bad.log_tail()}")
            return result
        # Every loop runs: the pids, for whoever injects a fault from outside (tests, operators).
        (out / "pids.json").write_text(json.dumps({c.name: c.proc.pid for c in children
                                                   if c.proc is not None}))
        t0 = time.monotonic()
        while (elapsed := time.monotonic() - t0) < args.duration:
            for c in children:
                c.poll_notify()
                if c.name not in died and not c.alive():
                    died.add(c.name)
                    fail(c, f"{c.name} died during the run (exit {c.proc.poll()}):\n"
                            f"{c.log_tail()}")
                    if n == 1 or c is recorder:
                        return result
            _progress(tty, f"  {elapsed:5.1f}/{args.duration:.1f} s  " + "  ".join(
                f"{c.name}: {c.status or 'running'}" for c in children))
            time.sleep(0.1)
    finally:
        _progress(tty, "")
        if n > 1:  # the closed loops end here (trace_metrics: until_ns)
            result["stop_ns"] = time.time_ns()
        # the controllers first (their last frame is safe), then the plants, the recorder last;
        # the axes together (terminate_all says why)
        for group in ([a["controller"] for a in axes], [a["plant"] for a in axes], [recorder]):
            started = [c for c in group if c.proc is not None]
            terminate_all(started)
            for c in started:
                if c.returncode not in (0, None) and c.name not in died:
                    fail(c, f"{c.name} exited {c.returncode}:\n{c.log_tail()}")
    return result


# -------------------------------------------------------------------------------------- report


def build_report(args: argparse.Namespace, scenario: Any, out: Path, run: dict[str, Any],
                 mode: str, machine: str, plot_dir: Path | None = None) -> dict[str, Any]:
    """The report of one axis (*run*'s children: the recorder, its controller and plant);
    *plot_dir* defaults to ``<out>/plots``."""
    from otsm_rt.reference import Reference
    from otsm_tools.bench.report import (
        bench_load,
        sim_band,
        trace_cross_check,
        trace_metrics,
        wire_load,
    )
    from otsm_tools.sim.engine import time_optimal

    mcap: Path = run["mcap"]
    errors = list(run["errors"])
    sp, plant = scenario.controller.setpoint, scenario.plant
    x1_0, x2_0 = Reference(sp.position, sp.velocity).error(plant.initial_position,
                                                           plant.initial_velocity, 0.0)
    plot_dir = plot_dir or out / "plots"
    report: dict[str, Any] = {
        "scenario": scenario.name,
        "node_id": scenario.controller.node_id,
        "bus": mode,
        "machine": machine,
        "channel": args.channel if mode != "virtual" else "virtual",
        "duration_s": args.duration,
        "alpha": scenario.controller.law.alpha,
        "sliding_condition": _sliding_condition(scenario),
        "time_optimal_s": time_optimal(scenario.controller.mass,
                                       scenario.controller.force_bound, x1_0, x2_0),
    }
    ccfg, pcfg = run.get("configs") or (scenario.controller, scenario.plant)
    relaxed: dict[str, Any] = run.get("relaxed_timeouts") or {}
    report["relaxed_timeouts"] = relaxed
    report["priorities"] = run.get("priorities")
    # Bus gaps are judged against the timeouts as configured (before any relaxation): how often
    # the strict watchdogs would have tripped on this run.
    strict = {
        "encoder": relaxed.get(FEEDBACK_TIMEOUT_KEY, {}).get(
            "configured", ccfg.watchdog.feedback_timeout_periods) * ccfg.period_s,
        "command": relaxed.get(COMMAND_TIMEOUT_KEY, {}).get(
            "configured", pcfg.command_timeout_periods) * pcfg.period_s,
    }
    metrics: dict[str, Any] = {}
    if mcap.exists():
        try:
            metrics = trace_metrics(mcap, scenario, tol=args.tol,
                                    plot_dir=None if args.no_plot else plot_dir,
                                    timeouts_s=strict, bitrate=args.bitrate,
                                    until_ns=run.get("stop_ns"))
        except Exception as exc:  # a broken trace is a failed run, reported, not a traceback
            errors.append(f"reading {mcap}: {exc}")
    else:
        errors.append(f"no trace written at {mcap}")
    frames_by_id = metrics.pop("trace_frames_by_id", None)
    raw_load = metrics.pop("trace_bus_load", None) or {}
    report.update(metrics)
    sender_stats: dict[str, dict[str, str]] = {}
    cpu: dict[str, float | None] = {}
    for c in run.get("children", []):
        stats = last_event(c.log_path, "stats")
        sender_stats[role(c.name)] = stats
        cpu[c.name] = _num(stats.get("cpu_percent"))
        if role(c.name) == "plant" and stats:
            report["period_lateness_us"] = {
                k: _num(stats.get(f"lateness_{k}_us")) for k in ("p50", "p99", "p999", "max")}
            report["missed_periods"] = int(_num(stats.get("missed_periods")) or 0)
            report["plant_stats"] = stats
        if role(c.name) == "controller" and stats:
            report["controller_stats"] = stats
            report["controller_faults"] = stats.get("faults")
            # other nodes' frames that reached this controller: 0 with kernel filters
            foreign = _num(stats.get("foreign_frames"))
            report["foreign_frames"] = None if foreign is None else int(foreign)
            report.setdefault("controller_cpu_percent", _num(stats.get("cpu_percent")))
    report.setdefault("missed_periods", None)
    report.setdefault("period_lateness_us", None)
    report.setdefault("controller_faults", None)
    faults = report["controller_faults"]
    if faults not in (None, "", "none", "0"):
        # A latched fault put the axis in the safe state (u = 0): never a clean run, even when
        # x1 happened to stay inside the tolerance (friction holds a stopped axis).
        errors.append(f"controller latched {faults} and went to the safe state (u = 0); "
                      f"see {run_log(run, 'controller')}"
                      + ("; the configured watchdog timeouts were kept on --bus virtual, where "
                         "three 1 kHz loops share one GIL (see bus_gaps)"
                         if mode == "virtual" and not relaxed else ""))
    if frames_by_id is not None:
        report.update(trace_cross_check(frames_by_id, sender_stats,
                                        report.get("trace_recorder")))
        if not report["trace_complete"]:
            errors.append(
                f"trace incomplete ({report['trace_missing_frames']} frames missing): "
                + "; ".join(report["trace_check"]["reasons"])
                + f" -- every figure above describes part of the run only; see {mcap}")
    else:
        report.setdefault("trace_complete", False)
        report.setdefault("trace_missing_frames", None)
    if report.get("residual_band") is not None:
        try:
            sim = sim_band(scenario, args.duration, args.tol)
        except ValueError as exc:  # a law the simulator refuses: say so, do not fail the run
            sim = {"residual_band": None, "error": str(exc)}
        report["sim_residual_band"] = sim.get("residual_band")
        report["sim_residual_band_p99"] = sim.get("residual_band_p99")
        report["residual_band_ratio"] = (report["residual_band"] / sim["residual_band"]
                                         if sim.get("residual_band") else None)
    report["bus_load"] = wire_load(raw_load, args.axes, args.bitrate, BUS_LOAD_WARN_PERCENT)
    report["bench_load"] = bench_load(cpu, [report["missed_periods"]])
    report["mcap"] = str(mcap)
    report["plots"] = str(plot_dir) if "plot_files" in report else None
    report["logs"] = {c.name: str(c.log_path) for c in run.get("children", [])}
    report["errors"] = errors
    # Settled: the axis entered the band and stayed in it to the end (a run that leaves it,
    # however late, is not; left_band_at says when).
    report["settled"] = (report.get("settling_time_s") is not None
                         and report.get("left_band_at") is None)
    report["ok"] = not errors and report["settled"]
    report["axes"] = [axis_summary(report)]
    return report


#: The figures of one axis the multi-axis table and every ``axes`` entry carry.
AXIS_FIGURES = ("node_id", "ok", "settled", "settling_time_s", "left_band_at", "residual_band",
                "residual_band_p99", "final_abs_x1", "regime", "reaction_latency_us",
                "period_lateness_us", "missed_periods", "controller_faults", "foreign_frames",
                "trace_complete",
                "errors")


def axis_summary(report: dict[str, Any]) -> dict[str, Any]:
    """The per-axis verdict of an axis report (the keys of AXIS_FIGURES)."""
    return {k: report.get(k) for k in AXIS_FIGURES}


def axes_report(args: argparse.Namespace, scenarios: list[Any], out: Path, run: dict[str, Any],
                mode: str, machine: str) -> dict[str, Any]:
    """The report of a multi-axis run: every axis judged on its own (:func:`build_report` over
    its controller, plant and the shared trace), the bus load once, ok when every axis is."""
    from otsm_tools.bench.report import bench_load

    recorder = [c for c in run.get("children", []) if role(c.name) == "recorder"]
    axes = []
    for k, (scn, axis) in enumerate(zip(scenarios, run.get("axes") or [], strict=False)):
        one = {"children": [*recorder, axis["controller"], axis["plant"]], "mcap": run["mcap"],
               "errors": [*run["errors"], *axis["errors"]], "configs": axis["configs"],
               "relaxed_timeouts": axis["relaxed_timeouts"], "stop_ns": run.get("stop_ns")}
        rep = build_report(axis_args(args, k), scn, out, one, mode, machine,
                           plot_dir=out / "plots" / f"axis{k}")
        rep.pop("axes")
        axes.append(rep)
    if not axes:  # nothing started: the run's errors say why
        axes = [build_report(args, scenarios[0], out, run, mode, machine)]
    first = axes[0]
    cpu: dict[str, float | None] = {}
    for a in axes:
        cpu.update(a["bench_load"]["cpu_percent_by_process"])
    report: dict[str, Any] = {
        "scenario": first["scenario"], "bus": mode, "machine": machine,
        "channel": first["channel"], "duration_s": args.duration, "axes_count": len(scenarios),
        "axes": axes,
        "bus_load": first["bus_load"],
        "bench_load": bench_load(cpu, [a.get("missed_periods") for a in axes]),
        "mcap": str(run["mcap"]),
        "errors": list(run["errors"]),
    }
    for a in axes:
        a.pop("bus_load")
        a.pop("bench_load")
    report["settled"] = all(a["settled"] for a in axes)
    report["ok"] = not report["errors"] and all(a["ok"] for a in axes)
    return report


def _sliding_condition(scenario: Any) -> dict[str, Any] | None:
    """The scenario's perturbed sliding condition (otsm_tools.sim.condition), as JSON."""
    from otsm_tools.sim.condition import scenario_condition

    cond = scenario_condition(scenario)
    return None if cond is None else cond.to_dict()


def _condition_line(cond: dict[str, Any] | None) -> list[str]:
    if not cond:
        return []
    return [f"  sliding condition xi*sign(x2) < U(1 - 1/(2 alpha_eff)): margin "
            f"{cond['margin']:.3g} ({'holds' if cond['holds'] else 'violated'}, alpha_eff "
            f"{cond['alpha_eff']:.3g})"]


def run_log(run: dict[str, Any], name: str) -> str:
    """The log file of child *name* of this run, for error messages."""
    for c in run.get("children", []):
        if role(c.name) == name:
            return str(c.log_path)
    return f"the {name} log"


def _fmt_dist(d: dict[str, Any] | None) -> str:
    if not d:
        return "n/a"
    return "  ".join(f"{k} {v:.1f}" if isinstance(v, int | float) else f"{k} n/a"
                     for k, v in d.items() if k in ("p50", "p99", "p999", "max"))


def format_report(r: dict[str, Any]) -> str:
    st = r.get("settling_time_s")
    to = r.get("time_optimal_s")
    left = r.get("left_band_at")
    entered = r.get("entered_band_at")
    lines = [
        f"otsm-bench  scenario={r['scenario']}  bus={r['bus']} ({r['machine']})  "
        f"channel={r['channel']}  duration={r['duration_s']} s  alpha={r['alpha']}",
        f"  settling time     {st:.3f} s" if isinstance(st, float) and left is None
        else "  settling time     never",
    ]
    if isinstance(st, float) and to and left is None:
        lines[-1] += f"   ({st / to:.2f}x the time-optimal {to:.3f} s)"
    pr = r.get("priorities")
    if pr:
        lines.append(f"  priorities        controller {pr['controller']} > plant {pr['plant']}"
                     f" (SCHED_FIFO{'' if pr.get('rt', True) else ', not applied: --no-rt'})")
    if isinstance(left, float):
        lines[-1] += (f"   (entered the band at {entered:.3f} s, LEFT it at {left:.3f} s)"
                      if isinstance(entered, float) else f"   (left the band at {left:.3f} s)")
    fx = r.get("final_abs_x1")
    band = r.get("residual_band")
    if isinstance(band, float):
        sim = r.get("sim_residual_band")
        ratio = r.get("residual_band_ratio")
        lines.append(f"  residual band     max {band:.3g}  p99 {r.get('residual_band_p99'):.3g}"
                     + (f"   (offline {sim:.3g}: {ratio:.1f}x)"
                        if isinstance(sim, float) and isinstance(ratio, float) else ""))
    sl = r.get("stalls")
    if sl:
        lines.append(f"  stalls            {sl['count']} encoder gaps > {sl['threshold_ms']:g} ms"
                     + (f" (max {sl['max_ms']:.1f} ms, total {sl['total_ms']:.1f} ms)"
                        if sl["count"] else ""))
    lines += [
        f"  final |x1|        {fx:.3g}" if isinstance(fx, float) else "  final |x1|        n/a",
        f"  regime            {r.get('regime', 'n/a')}",
        *_condition_line(r.get("sliding_condition")),
        f"  max |u|           {r.get('max_abs_u', 'n/a')}",
        f"  reaction latency  {_fmt_dist(r.get('reaction_latency_us'))}  (us)",
        f"  period lateness   {_fmt_dist(r.get('period_lateness_us'))}  (us)",
        f"  missed periods    {r.get('missed_periods')}",
        f"  rejected frames   {r.get('rejected_frames')}",
        f"  trace             {r['mcap']}"
        + ("" if "trace_complete" not in r else "  (complete: every frame the plant and the "
           "controller sent)" if r["trace_complete"] else
           f"  (INCOMPLETE: {r.get('trace_missing_frames')} frames missing)"),
    ]
    if r.get("plots"):
        lines.append(f"  plots             {r['plots']}")
    gaps = r.get("bus_gaps") or {}
    for what, key in (("encoder", "controller feedback"), ("command", "plant command")):
        g = gaps.get(what)
        if g and g.get("max_gap_ms") is not None:
            lines.append(f"  {what + ' gaps':<18}{g['over_timeout']} longer than the {key} "
                         f"timeout {g['timeout_ms']:g} ms (max gap {g['max_gap_ms']:.1f} ms)")
    for key, v in (r.get("relaxed_timeouts") or {}).items():
        # the age bound that moves with each timeout is part of what changed: say it
        also = "".join(f", {k} -> {v[k]:g}" for k in ("max_feedback_age_periods",
                                                      "stale_command_periods") if k in v)
        lines.append(f"  relaxed timeout   {key} {v['configured']:g} -> {v['used']:g} periods"
                     f"{also} ({v['why']})")
    lines += _load_lines(r)
    for e in r.get("errors", []):
        lines.append(f"  ERROR: {e}")
    if r.get("controller_faults") not in (None, "none", "0", ""):
        lines.append(f"  controller faults {r['controller_faults']}")
    lines.append("  result            " + verdict_text(r))
    return "\n".join(lines)


def verdict_text(r: dict[str, Any]) -> str:
    """ok, or why an axis report failed."""
    if r["ok"]:
        verdict = "ok"
    elif r.get("errors"):
        verdict = "FAILED"
    elif isinstance(r.get("left_band_at"), float):
        verdict = f"FAILED: left the band at {r['left_band_at']:.3f} s (not settled)"
    else:
        verdict = "FAILED: did not settle"
    return verdict


def _load_lines(r: dict[str, Any]) -> list[str]:
    """The bus load against the wire and what limits the bench on this machine."""
    lines = []
    b = r.get("bus_load")
    if b:
        lines.append(f"  bus load          {b['percent']:.1f} % of {b['bitrate'] / 1e6:g} Mbit/s "
                     f"(peak {b['peak_percent'] or 0:.1f} %), {b['frames_per_s']:.0f} frames/s, "
                     f"{b['mean_bits_per_frame']:.1f} bits/frame stuffed")
        if b.get("max_axes"):
            lines.append(f"  wire capacity     {b['per_axis_percent']:.1f} % per axis: at most "
                         f"{b['max_axes']} such axes, {b['max_axes_below_warning']} below "
                         f"{b['warn_percent']:g} %")
        if b.get("warning"):
            lines.append(f"  WARNING: {b['warning']}")
    c = r.get("bench_load")
    if c and c.get("cpu_percent_total") is not None:
        lines.append(f"  bench CPU         {c['cpu_percent_total']:.0f} % over {c['processes']} "
                     f"processes on {c['cpus']} CPU(s) ({c['cpu_share_percent']:.0f} % of the "
                     f"machine), {c['missed_periods_total']} missed periods")
    return lines


def _cell(v: Any, fmt: str) -> str:
    return format(v, fmt) if isinstance(v, int | float) else "n/a"


def format_axes_report(r: dict[str, Any]) -> str:
    """The multi-axis table: one row per axis, then the bus load and the overall verdict."""
    lines = [f"otsm-bench  scenario={r['scenario']}  bus={r['bus']} ({r['machine']})  "
             f"channel={r['channel']}  duration={r['duration_s']} s  axes={r['axes_count']}",
             "  node  settled  settle s  band max  regime          latency p50/p99 us  "
             "missed  faults       result"]
    for a in r["axes"]:
        lat = a.get("reaction_latency_us") or {}
        st = a.get("settling_time_s") if a.get("left_band_at") is None else None
        lines.append(
            f"  {a['node_id']:>4}  {'yes' if a['settled'] else 'NO':<7}  {_cell(st, '8.3f'):>8}"
            f"  {_cell(a.get('residual_band'), '8.2g'):>8}  {str(a.get('regime')):<14}"
            f"  {_cell(lat.get('p50'), '.0f'):>8}/{_cell(lat.get('p99'), '.0f'):<9}"
            f"  {str(a.get('missed_periods')):>6}  {str(a.get('controller_faults')):<11}"
            f"  {verdict_text(a)}")
    lines += _load_lines(r)
    lines.append(f"  trace             {r['mcap']}")
    for a in r["axes"]:
        for e in a.get("errors", []):
            if e not in r["errors"]:
                lines.append(f"  ERROR (node {a['node_id']}): {e}")
    for e in r["errors"]:
        lines.append(f"  ERROR: {e}")
    lines.append("  result            " + ("ok: every axis settled" if r["ok"] else
                                           "FAILED: " + ", ".join(
                                               f"node {a['node_id']}" for a in r["axes"]
                                               if not a["ok"]) if any(not a["ok"] for a in
                                                                      r["axes"]) else "FAILED"))
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())

