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
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from otsm_rt.log import parse_fields as parse_logfmt
from otsm_tools.bench.procs import Child, wait_ready

EXIT_OK = 0
EXIT_RUN_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143

WHY_GUEST = ("UML guest: one CPU with slow system calls stalls the loops for tens of ms under "
             "host load (correctness here, not timing); --strict-timeouts keeps it")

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
                   help="scenario override, e.g. controller.law.alpha=0.5 (repeatable)")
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


def _check_args(args: argparse.Namespace) -> None:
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

    from otsm_rt.config import ConfigError, load_scenario

    try:
        _check_args(args)
        scenario = load_scenario(args.scenario, args.set)
        with tempfile.TemporaryDirectory(prefix="otsm-bench-") as tmp:
            child_configs(args, *write_configs(scenario, Path(tmp), args.channel, "socketcan"))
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
            run = run_processes(args, scenario, out, relax=WHY_GUEST if guest else None)
    except KeyboardInterrupt as exc:  # the children were stopped in order on the way out
        _say(f"\notsm-bench: {'terminated' if isinstance(exc, Terminated) else 'interrupted'}"
             f"; partial run in {out}")
        return EXIT_TERMINATED if isinstance(exc, Terminated) else EXIT_INTERRUPTED
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    report = build_report(args, scenario, out, run, mode, machine)
    if args.json:
        print(json.dumps(report, sort_keys=False))
    else:
        print(format_report(report))
    return EXIT_OK if report["ok"] else EXIT_RUN_FAILED


# ----------------------------------------------------------------------------------- processes


def write_configs(scenario: Any, out: Path, channel: str, interface: str) -> tuple[Path, Path]:
    """Write the scenario's controller and plant sections as standalone YAML files for the children."""
    import yaml

    from otsm_rt.config import to_dict

    ctrl = to_dict(scenario.controller)
    plant = to_dict(scenario.plant)
    for section in (ctrl, plant):
        section["bus"] = {**(section.get("bus") or {}), "interface": interface, "channel": channel}
    cpath = out / "controller.yaml"
    ppath = out / "plant.yaml"
    cpath.write_text(yaml.safe_dump(ctrl, sort_keys=False))
    ppath.write_text(yaml.safe_dump(plant, sort_keys=False))
    return cpath, ppath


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


def run_processes(args: argparse.Namespace, scenario: Any, out: Path,
                  relax: str | None = None) -> dict[str, Any]:
    """Start recorder, controller, plant; run; stop in order; return what happened.

    *relax* (a reason) raises both watchdog timeouts as ``--bus virtual`` does — used in the UML
    guest, whose one CPU stalls for tens of ms under host load — and the report lists it.
    """
    from otsm_tools.bench.virtual import relax_timeouts

    cpath, ppath = write_configs(scenario, out, args.channel, "socketcan")
    configs = child_configs(args, cpath, ppath)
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
    prio = bench_priorities(*configs)
    if prio["controller"] != configs[0].realtime.priority:
        extra_c += ["--set", f"realtime.priority={prio['controller']}"]
    mcap = out / "run.mcap"
    py = sys.executable
    rt = ["--no-rt"] if args.no_rt else []
    # The recorder runs at SCHED_FIFO just below the loops (its default from these configs),
    # or at the normal policy with --no-rt like them.
    recorder = Child("recorder", [py, "-m", "otsm_tools.trace", "record", "--interface",
                                  "socketcan", "--channel", args.channel, "--out", str(mcap),
                                  "--config", str(cpath), "--config", str(ppath),
                                  "--meta", f"scenario={scenario.name}", *rt], out)
    controller = Child("controller", [py, "-m", "otsm_rt.cli", "--config", str(cpath),
                                      "--interface", "socketcan", "--channel", args.channel,
                                      "--auto-enable", *rt, *args.controller_arg, *extra_c],
                       out)
    plant = Child("plant", [py, "-m", "plant_emulator", "--config", str(ppath), "--interface",
                            "socketcan", "--channel", args.channel, *rt, *args.plant_arg,
                            *extra_p], out)
    children = [recorder, controller, plant]
    tty = (sys.stderr.isatty() or os.environ.get("OTSM_BENCH_PROGRESS") == "1") and not args.json
    result: dict[str, Any] = {"children": children, "mcap": mcap, "errors": [],
                              "configs": configs, "relaxed_timeouts": relaxed,
                              "priorities": {**prio, "rt": not args.no_rt}}
    died: set[str] = set()
    try:
        # The recorder first and alone: everything the controller and the plant send is then
        # sent while it records (the trace cross-check relies on it); the controller next, so
        # the loop sees the plant's first frame.
        bad = None
        for c in (recorder, controller, plant):
            c.start()
            bad = wait_ready([c], args.ready_timeout)
            if bad is not None:
                break
        if bad is not None:
            result["errors"].append(
                f"{bad.name} did not become ready (exit {bad.proc.poll() if bad.proc else None}):"
                f"\n{bad.log_tail()}")
            return result
        t0 = time.monotonic()
        while (elapsed := time.monotonic() - t0) < args.duration:
            for c in children:
                c.poll_notify()
                if not c.alive():
                    died.add(c.name)
                    result["errors"].append(f"{c.name} died during the run (exit "
                                            f"{c.proc.poll()}):\n{c.log_tail()}")
                    return result
            _progress(tty, f"  {elapsed:5.1f}/{args.duration:.1f} s  " + "  ".join(
                f"{c.name}: {c.status or 'running'}" for c in children))
            time.sleep(0.1)
    finally:
        _progress(tty, "")
        for c in (controller, plant, recorder):  # controller first: its last frame is safe
            if c.proc is not None:
                c.terminate()
                if c.returncode not in (0, None) and c.name not in died:
                    result["errors"].append(f"{c.name} exited {c.returncode}:\n{c.log_tail()}")
    return result


# -------------------------------------------------------------------------------------- report


def build_report(args: argparse.Namespace, scenario: Any, out: Path, run: dict[str, Any],
                 mode: str, machine: str) -> dict[str, Any]:
    from otsm_rt.reference import Reference
    from otsm_tools.bench.report import sim_band, trace_cross_check, trace_metrics
    from otsm_tools.sim.engine import time_optimal

    mcap: Path = run["mcap"]
    errors = list(run["errors"])
    sp, plant = scenario.controller.setpoint, scenario.plant
    x1_0, x2_0 = Reference(sp.position, sp.velocity).error(plant.initial_position,
                                                           plant.initial_velocity, 0.0)
    report: dict[str, Any] = {
        "scenario": scenario.name,
        "bus": mode,
        "machine": machine,
        "channel": args.channel if mode != "virtual" else "virtual",
        "duration_s": args.duration,
        "alpha": scenario.controller.law.alpha,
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
                                    plot_dir=None if args.no_plot else out / "plots",
                                    timeouts_s=strict)
        except Exception as exc:  # a broken trace is a failed run, reported, not a traceback
            errors.append(f"reading {mcap}: {exc}")
    else:
        errors.append(f"no trace written at {mcap}")
    frames_by_id = metrics.pop("trace_frames_by_id", None)
    report.update(metrics)
    sender_stats: dict[str, dict[str, str]] = {}
    for c in run.get("children", []):
        stats = last_event(c.log_path, "stats")
        sender_stats[c.name] = stats
        if c.name == "plant" and stats:
            report["period_lateness_us"] = {
                k: _num(stats.get(f"lateness_{k}_us")) for k in ("p50", "p99", "p999", "max")}
            report["missed_periods"] = int(_num(stats.get("missed_periods")) or 0)
            report["plant_stats"] = stats
        if c.name == "controller" and stats:
            report["controller_stats"] = stats
            report["controller_faults"] = stats.get("faults")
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
    report["mcap"] = str(mcap)
    report["plots"] = str(out / "plots") if "plot_files" in report else None
    report["logs"] = {c.name: str(c.log_path) for c in run.get("children", [])}
    report["errors"] = errors
    # Settled: the axis entered the band and stayed in it to the end (a run that leaves it,
    # however late, is not; left_band_at says when).
    report["settled"] = (report.get("settling_time_s") is not None
                         and report.get("left_band_at") is None)
    report["ok"] = not errors and report["settled"]
    return report


def run_log(run: dict[str, Any], name: str) -> str:
    """The log file of child *name* of this run, for error messages."""
    for c in run.get("children", []):
        if c.name == name:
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
        lines.append(f"  relaxed timeout   {key} {v['configured']:g} -> {v['used']:g} periods "
                     f"({v['why']})")
    for e in r.get("errors", []):
        lines.append(f"  ERROR: {e}")
    if r.get("controller_faults") not in (None, "none", "0", ""):
        lines.append(f"  controller faults {r['controller_faults']}")
    if r["ok"]:
        verdict = "ok"
    elif r.get("errors"):
        verdict = "FAILED"
    elif isinstance(r.get("left_band_at"), float):
        verdict = f"FAILED: left the band at {r['left_band_at']:.3f} s (not settled)"
    else:
        verdict = "FAILED: did not settle"
    lines.append("  result            " + verdict)
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())

