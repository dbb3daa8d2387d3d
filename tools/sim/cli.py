"""``otsm-sim``: run the offline simulation of one or more scenarios, or a batch sweep.

::

    otsm-sim [--scenario all|none|friction|harmonic|binary|PATH ...] [--json] [--tol 1e-2]
             [--alpha A] [--duration S] [--set key=value ...] [--plot DIR]
    otsm-sim sweep (--alpha A:B:N | --x0 A:B:N) [--v0 ...] [--scenario NAME] [--json] [--tol]
             [--duration S] [--set key=value ...] [--plot DIR] [--no-regime]

Human-readable table by default; ``--json`` prints one JSON object per scenario (or per sweep
trajectory) per line.  ``--set`` keys are dotted paths from the scenario file's root
(``--set plant.perturbation.harmonic.amplitude=0.3``, ``--set controller.law.kind=tsm``).
A configuration error prints ``<file>: <key>: <message>`` on stderr and exits with 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

EXIT_OK = 0
EXIT_CONFIG = 2

_PLOT_ALPHAS = (0.3, 0.5, 0.6)


class _UsageError(Exception):
    """A bad command line (exit 2, like argparse)."""


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.add_argument("--tol", type=float, default=1e-2, metavar="TOL",
                   help="settling band |x1| < TOL (default 1e-2)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="simulated time in seconds (default: the scenario's duration_s)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key (dotted path, value parsed as YAML); repeatable")
    p.add_argument("--plot", metavar="DIR", help="write PNG figures into DIR")


def _run_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="otsm-sim",
        description="Offline closed-loop simulation of OTSM scenarios (same law, plant, "
        "perturbation and encoder code as the daemon and the emulator).",
        epilog="Subcommand: `otsm-sim sweep --help` for batch sweeps over alpha or x0.",
    )
    p.add_argument("--scenario", action="append", metavar="NAME|PATH",
                   help="all (the default), a shipped scenario name, or a YAML path; repeatable")
    p.add_argument("--alpha", type=float, metavar="A", help="override controller.law.alpha")
    _add_common(p)
    return p


def _sweep_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="otsm-sim sweep",
        description="Vectorised batch sweep of one scenario over alpha and/or the initial "
        "state.  RANGE is START:STOP:COUNT (inclusive, evenly spaced) or a comma list.",
    )
    p.add_argument("--scenario", default="none", metavar="NAME|PATH",
                   help="scenario to sweep (default none)")
    p.add_argument("--alpha", metavar="RANGE", help="OTSM alpha values, e.g. 0.1:1.0:19")
    p.add_argument("--x0", metavar="RANGE", help="initial positions, e.g. -2:2:41")
    p.add_argument("--v0", metavar="RANGE", help="initial velocities")
    p.add_argument("--no-regime", action="store_true",
                   help="skip the regime tracker (about 2x faster; regime reported as null)")
    _add_common(p)
    return p


def parse_range(text: str, what: str) -> np.ndarray:
    """``"a:b:n"`` -> n evenly spaced values from a to b inclusive; ``"a,b,c"`` -> a list."""
    t = text.strip()
    try:
        if ":" in t:
            parts = t.split(":")
            if len(parts) != 3:
                raise ValueError
            a, b, n = float(parts[0]), float(parts[1]), int(parts[2])
            if n < 1:
                raise ValueError
            vals = np.linspace(a, b, n)
        else:
            vals = np.array([float(x) for x in t.split(",") if x.strip()])
    except ValueError:
        raise _UsageError(
            f"--{what} {text!r}: expected START:STOP:COUNT (COUNT >= 1) or a comma list"
        ) from None
    if vals.size == 0 or not np.all(np.isfinite(vals)):
        raise _UsageError(f"--{what} {text!r}: values must be finite")
    return vals


def _fmt(v: Any, spec: str) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and not math.isfinite(v):
        return "nan"
    return format(v, spec)


_COLUMNS = (
    ("scenario", "scenario", "<18", "s"),
    ("law", "law", "<9", "s"),
    ("alpha", "alpha", ">6", ".3g"),
    ("settle[s]", "settling_time_s", ">9", ".3f"),
    ("t_opt[s]", "time_optimal_s", ">8", ".3f"),
    ("ratio", "settling_ratio", ">6", ".3f"),
    ("switches", "switches", ">8", "d"),
    ("max|u|", "max_abs_u", ">7", ".3g"),
    ("final|x1|", "final_abs_x1", ">10", ".2e"),
    ("margin", "sliding_margin", ">7", ".3g"),
    ("regime", "regime", "<12", "s"),
)


def _table(rows: Sequence[dict[str, Any]], extra: Sequence[str] = ()) -> str:
    cols = [(h, k, a, f) for h, k, a, f in _COLUMNS]
    for e in extra:
        cols.insert(1, (e, e, ">8", ".4g"))
    head = " ".join(format(h, a) for h, _, a, _ in cols)
    lines = [head, "-" * len(head)]
    for r in rows:
        r = {**r, "sliding_margin": (r.get("sliding_condition") or {}).get("margin")}
        lines.append(" ".join(format(_fmt(r.get(k), f), a) for _, k, a, f in cols))
    return "\n".join(lines)


def _emit_json(rows: Sequence[dict[str, Any]], out: Any) -> None:
    for r in rows:
        out.write(json.dumps(r, allow_nan=False, sort_keys=False) + "\n")


def _overrides(args: argparse.Namespace, alpha: float | None) -> list[str]:
    ov = list(args.overrides)
    if alpha is not None:
        ov.append(f"controller.law.alpha={alpha!r}")
    if args.duration is not None:
        ov.append(f"duration_s={args.duration!r}")
    return ov


def _check_tol(tol: float) -> None:
    if not (math.isfinite(tol) and tol > 0.0):
        raise _UsageError(f"--tol must be finite and > 0, got {tol!r}")


def _run(args: argparse.Namespace) -> int:
    from otsm_rt import config
    from otsm_tools.sim.engine import metrics, simulate

    _check_tol(args.tol)
    names: list[str] = []
    for item in args.scenario or ["all"]:
        if item == "all":
            names.extend(config.list_scenarios())
        else:
            names.append(item)
    if not names:
        raise _UsageError("no scenarios found (config/scenarios/*.yaml)")
    ov = _overrides(args, args.alpha)
    scenarios = [config.load_scenario(n, ov) for n in names]  # all validated before any run
    rows = []
    runs = []
    for sc in scenarios:
        try:
            r = simulate(sc)
        except ValueError as e:  # a law the config accepted but the engine cannot build
            raise config.ConfigError(sc.source, "controller.law", str(e)) from None
        m = metrics(r, tol=args.tol)
        m["sliding_condition"] = _sliding_condition(sc)
        rows.append(m)
        runs.append((sc, r, m))
        if args.json:
            _emit_json([m], sys.stdout)
            sys.stdout.flush()
    if not args.json:
        print(_table(rows))
    if args.plot:
        for p in _plots_run(Path(args.plot), runs):
            print(f"wrote {p}", file=sys.stderr if args.json else sys.stdout)
    return EXIT_OK


def _sliding_condition(scenario: Any, alpha: float | None = None) -> dict[str, Any] | None:
    """The perturbed sliding condition for the scenario (``alpha`` overriding its own), as
    JSON: threshold, push, margin (force units), alpha_eff, alpha_min; None for non-OTSM."""
    from otsm_tools.sim.condition import scenario_condition

    if alpha is not None:
        from otsm_tools.sim.engine import with_alpha

        scenario = with_alpha(scenario, alpha)
    cond = scenario_condition(scenario)
    return None if cond is None else cond.to_dict()


def _plots_run(outdir: Path, runs: Sequence[tuple[Any, Any, dict[str, Any]]]) -> list[Path]:
    from otsm_rt.laws import make_law
    from otsm_tools.sim import plots
    from otsm_tools.sim.engine import simulate

    written = []
    # Fig. 2: unperturbed, from (-1, 0), alpha in {0.3, 0.5, 0.6}
    base = runs[0][0]
    plant = dataclasses.replace(
        base.plant,
        perturbations=(),
        initial_position=base.controller.setpoint.position - 1.0,
        initial_velocity=base.controller.setpoint.velocity,
        encoder=dataclasses.replace(base.plant.encoder, counts_per_unit=None, velocity="true",
                                    position_noise=0.0, velocity_noise=0.0),
    )
    results, laws = [], []
    for a in _PLOT_ALPHAS:
        law_cfg = dataclasses.replace(base.controller.law, kind="otsm", alpha=a)
        ctrl = dataclasses.replace(base.controller, law=law_cfg)
        sc = dataclasses.replace(base, name=f"alpha={a:g}", controller=ctrl, plant=plant)
        results.append(simulate(sc))
        laws.append(make_law(law_cfg, ctrl.mass, ctrl.force_bound))
    written.append(plots.plot_alpha_phase(results, laws, outdir / "phase_alpha.png"))
    # Fig. 1: the time-optimal parabola, with the sampled bang-bang loop on the same plant
    bb = dataclasses.replace(base.controller.law, kind="bang_bang")
    bb_run = simulate(dataclasses.replace(base, name="bang_bang", plant=plant,
                                          controller=dataclasses.replace(base.controller,
                                                                         law=bb)))
    written.append(plots.plot_time_optimal(
        plant.mass, min(base.controller.force_bound, plant.force_bound),
        outdir / "time_optimal.png", x1_0=-1.0,
        trajectory=(bb_run.x1, bb_run.x2, f"bang-bang law, sampled at {base.plant.period_s * 1e3:g} ms")))
    for sc, r, m in runs:
        law = make_law(sc.controller.law, sc.controller.mass, sc.controller.force_bound)
        idx = plots.settle_index_of(m["settling_time_s"], r.dt)
        written.append(plots.plot_scenario(r, law, outdir / f"{_safe(sc.name)}.png",
                                           settle_index=idx, title=sc.description))
        written.append(plots.plot_steady_state(r.t, r.x1, outdir / f"{_safe(sc.name)}_steady.png",
                                               settle_index=idx, title=sc.description))
    return written


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name) or "scenario"


def _sweep(args: argparse.Namespace) -> int:
    from otsm_rt import config
    from otsm_tools.sim.engine import batch_metrics, simulate_batch

    _check_tol(args.tol)
    if args.alpha is None and args.x0 is None and args.v0 is None:
        raise _UsageError("sweep needs at least one of --alpha, --x0, --v0")
    alphas = None if args.alpha is None else parse_range(args.alpha, "alpha")
    x0 = None if args.x0 is None else parse_range(args.x0, "x0")
    v0 = None if args.v0 is None else parse_range(args.v0, "v0")
    sizes = {k: v.size for k, v in (("alpha", alphas), ("x0", x0), ("v0", v0))
             if v is not None and v.size > 1}
    if len(set(sizes.values())) > 1:
        raise _UsageError(f"sweep ranges must have the same count (or 1): {sizes}")
    sc = config.load_scenario(args.scenario, _overrides(args, None))
    if alphas is not None and sc.controller.law.kind != "otsm":
        raise config.ConfigError(sc.source, "controller.law.kind",
                                 f"an --alpha sweep needs otsm, got {sc.controller.law.kind!r}")
    n = max(sizes.values(), default=1)
    record = bool(args.plot) and n <= 400
    try:
        batch = simulate_batch(sc, alphas=alphas, x0=x0, v0=v0, tol=args.tol, record=record,
                               regime=not args.no_regime)
    except ValueError as e:
        raise config.ConfigError(sc.source, "controller.law", str(e)) from None
    rows = batch_metrics(batch)
    for r in rows:
        r["sliding_condition"] = _sliding_condition(sc, r["alpha"])
    swept = [k for k, v in (("alpha", alphas), ("x0", x0), ("v0", v0)) if v is not None]
    if args.json:
        _emit_json(rows, sys.stdout)
    else:
        print(_table(rows, extra=[k for k in swept if k != "alpha"]))
    if args.plot:
        from otsm_tools.sim import plots

        key = next((k for k in swept if sizes.get(k)), swept[0])
        values = {"alpha": batch.alpha, "x0": batch.x0, "v0": batch.v0}[key]
        trajs = []
        if batch.arrays is not None:
            pick = np.unique(np.linspace(0, n - 1, min(n, 8)).round().astype(int))
            trajs = [(float(values[i]), batch.arrays["x1"][i], batch.arrays["x2"][i])
                     for i in pick]
        p = plots.plot_sweep(np.asarray(values), key, rows,
                             Path(args.plot) / f"sweep_{key}.png", trajs)
        print(f"wrote {p}", file=sys.stderr if args.json else sys.stdout)
    return EXIT_OK


def _join_negative_ranges(argv: list[str]) -> list[str]:
    """``--x0 -1:1:5`` -> ``--x0=-1:1:5`` (argparse would read -1:1:5 as an option)."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a in ("--alpha", "--x0", "--v0") and i + 1 < len(argv) and argv[i + 1][:1] == "-":
            nxt = argv[i + 1]
            if len(nxt) > 1 and (nxt[1].isdigit() or nxt[1] == "."):
                out.append(f"{a}={nxt}")
                i += 2
                continue
        out.append(a)
        i += 1
    return out


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    sweep = bool(argv) and argv[0] == "sweep"
    if argv and argv[0] in ("sweep", "run"):
        argv = argv[1:]
    if sweep:
        argv = _join_negative_ranges(argv)
    parser = _sweep_parser() if sweep else _run_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse: --help (0) or a usage error (2)
        return int(e.code or 0)
    from otsm_rt.config import ConfigError

    try:
        return _sweep(args) if sweep else _run(args)
    except ConfigError as e:
        print(f"{parser.prog}: {e}", file=sys.stderr)
        return EXIT_CONFIG
    except _UsageError as e:
        print(f"{parser.prog}: error: {e}", file=sys.stderr)
        return EXIT_CONFIG
    except BrokenPipeError:  # `otsm-sim --json | head`
        return EXIT_OK


if __name__ == "__main__":
    raise SystemExit(main())
