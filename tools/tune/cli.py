"""``otsm-tune``: identify the plant from a recorded run and recommend alpha.

::

    otsm-tune TRACE [--node N] [--json] [--write-config OUT.yaml] [--pick sliding|fastest]
                    [--margin 0.1] [--source auto|velocity|position]

TRACE is an MCAP from ``otsm-bench`` or ``otsm-trace record`` (the service).  The estimate uses
the Encoder position/velocity and the ForceCommand force only (what a real axis records); the
controller config recorded in the trace gives U, the period and the set point, the recorded
emulator config (a bench run) the integrator and encoder the prediction simulates.  See
:mod:`otsm_tools.tune.identify` for the method and :mod:`otsm_tools.tune.recommend` for the two
recommendations.  ``--write-config`` writes the recorded controller config with the identified
mass and the picked alpha (``--pick``, default the sliding one when it exists) and a comment
saying where they came from.

Exit status: 0 identified (and written); 1 the run does not determine the plant (the message
says why); 2 bad command line, unreadable trace or config.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

EXIT_OK = 0
EXIT_NOT_IDENTIFIED = 1
EXIT_USAGE = 2
NS = 1_000_000_000
PROG = "otsm-tune"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Identify the plant (mass, perturbation) from a recorded run and "
        "recommend alpha with the perturbed sliding condition and the simulator.")
    p.add_argument("trace", help="MCAP trace (otsm-bench run.mcap, otsm-trace record)")
    p.add_argument("--node", type=int, help="axis (default: the first with Encoder frames)")
    p.add_argument("--json", action="store_true", help="one JSON object instead of a table")
    p.add_argument("--write-config", metavar="OUT.yaml", type=Path,
                   help="write the controller config with the identified mass and alpha")
    p.add_argument("--pick", choices=("sliding", "fastest"), default="sliding",
                   help="which alpha goes into the config and the top-level figures "
                   "[sliding; fastest when no alpha keeps sliding]")
    p.add_argument("--margin", type=float, default=0.1, metavar="FRACTION",
                   help="margin of the sliding condition, as a fraction of U [0.1]")
    p.add_argument("--source", choices=("auto", "velocity", "position"), default="auto",
                   help="what the acceleration is read from [auto: the recorded velocity "
                   "unless it is filtered, then the position difference]")
    return p


class _Usage(Exception):
    """Exit 2 with this message."""


def _configs(run: dict[str, Any]) -> tuple[Any, Any]:
    """(controller config, emulator plant config or None) recorded for the run's axis."""
    from otsm_rt import config
    from otsm_tools.trace.frames import recorded_config

    ctrl = run["config"] or config.controller_config_from_dict({"axis": {"node_id":
                                                                         run["node"]}})
    return ctrl, recorded_config(run["metadata"], "plant", run["node"])


def analyse(path: str | Path, *, node: int | None = None, margin: float = 0.1,
            source: str = "auto", pick: str = "sliding") -> dict[str, Any]:
    """Everything ``otsm-tune`` reports for one trace (raises IdentificationError, TraceError,
    ValueError)."""
    from otsm_tools.trace.plot import load_run
    from otsm_tools.tune.identify import applied_force, identify
    from otsm_tools.tune.recommend import recommend

    run = load_run(path, node, progress=None, warn=lambda _t: None)
    ctrl, plant = _configs(run)
    enc_t = run["enc_t"].astype(np.float64) / NS
    cmd_t = run["cmd_t"].astype(np.float64) / NS
    period = float(ctrl.period_s)
    # a drive holds the last command until its own timeout (the emulator's, when recorded)
    hold = plant.command_timeout_periods - 1.0 if plant is not None else 2.5
    u, known = applied_force(enc_t, cmd_t, run["force"], period, max_age=max(hold, 1.0))
    ident = identify(enc_t, run["position"], run["velocity"], u, known,
                     force_bound=float(ctrl.force_bound), period_s=period,
                     v_ref=float(ctrl.setpoint.velocity), source=source)
    rec = recommend(ident, ctrl, plant, margin=margin)
    chosen = rec.fastest if pick == "fastest" or rec.sliding is None else rec.sliding
    recorded = None
    if ctrl.law.kind == "otsm":
        from otsm_tools.sim.condition import condition

        recorded = condition(ctrl.law.alpha, ident.perturbation.push, model_mass=ctrl.mass,
                             plant_mass=ident.mass, force_bound=ctrl.force_bound).to_dict()
    p = ident.perturbation
    return {
        "trace": str(path),
        "node": run["node"],
        "mass": ident.mass,
        "mass_ci95": [_finite(b) for b in ident.mass_ci95],
        "mass_rel_se": ident.mass_rel_se,
        "force_bound": ident.force_bound,
        "perturbation_bound": p.bound,
        "perturbation": p.to_dict(),
        "alpha": chosen.alpha,
        "pick": "sliding" if chosen is rec.sliding else "fastest",
        "predicted_settling_time_s": chosen.settling_time_s,
        "regime": chosen.regime,
        "recommendations": {
            "sliding": None if rec.sliding is None else rec.sliding.to_dict(),
            "sliding_note": rec.sliding_note,
            "fastest": rec.fastest.to_dict(),
            "margin": rec.margin,
        },
        "recorded": {"mass": ctrl.mass, "law": ctrl.law.kind,
                     "alpha": ctrl.law.alpha if ctrl.law.kind == "otsm" else None,
                     "config": "trace" if run["config"] is not None else "defaults",
                     "emulator": plant is not None, "sliding_condition": recorded},
        "method": ident.to_dict()["method"],
        "prediction": {"integrator": rec.scenario.plant.integrator,
                       "encoder_velocity": rec.scenario.plant.encoder.velocity,
                       "start": [ident.x0, ident.v0],
                       "setpoint": [ctrl.setpoint.position, ctrl.setpoint.velocity],
                       "duration_s": rec.scenario.duration_s},
        "truncated": bool(run["truncated"]),
        "_controller": ctrl,
        "_identification": ident,
    }


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def config_text(result: dict[str, Any], now: datetime | None = None) -> str:
    """The controller YAML ``--write-config`` writes: the recorded config with the identified
    mass and the picked alpha, headed by a comment saying where they came from."""
    import dataclasses

    import yaml

    from otsm_rt import config
    from otsm_tools.tune.recommend import config_mass

    ctrl = result["_controller"]
    law = dataclasses.replace(ctrl.law, kind="otsm", alpha=result["alpha"])
    cfg = dataclasses.replace(ctrl, mass=config_mass(result["mass"]), law=law)
    body = yaml.safe_dump(config.to_dict(cfg), sort_keys=False)
    when = (now or datetime.now(UTC)).strftime("%Y-%m-%dT%H:%M:%SZ")
    p = result["perturbation"]
    lo, hi = result["mass_ci95"]
    rec = result["recommendations"][result["pick"]]
    cond = rec["sliding_condition"]
    lines = [
        f"# otsm-controller configuration written by otsm-tune on {when}",
        f"# from {result['trace']} (axis {result['node']}; {result['method']['rows']} saturated"
        f" intervals, {result['method']['switches']} switches, velocity model "
        f"{result['method']['velocity_model']} from the {result['method']['source']}):",
        f"#   mass {cfg.mass:.4g} identified (95 %: {lo:.4g} .. {_fmt(hi, '.4g')}); the recorded"
        f" run assumed {result['recorded']['mass']:.4g}",
        f"#   perturbation: {p['character']}; mean {p['mean']:.3g}, {p['min']:.3g} .. "
        f"{p['max']:.3g}, push along x2 <= {p['push']:.3g}",
        f"#   law.alpha {result['alpha']:g}: the {result['pick']} recommendation; sliding "
        f"condition xi*sign(x2) < U(1 - 1/(2 alpha)) with margin {cond['margin']:.3g}",
        f"#   otsm-sim predicts settling in {_fmt(result['predicted_settling_time_s'], '.3f')} s"
        f" ({result['regime']}) for the recorded move",
        "# Every other key is the recorded controller config.",
    ]
    return "\n".join(lines) + "\n" + body


def _fmt(v: Any, spec: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return format(v, spec)


def format_table(r: dict[str, Any]) -> str:
    p = r["perturbation"]
    m = r["method"]
    rec = r["recommendations"]
    lo, hi = r["mass_ci95"]
    lines = [
        f"otsm-tune  {r['trace']}  axis{r['node']}  ({m['rows']} saturated intervals, "
        f"{m['switches']} switches; velocity model {m['velocity_model']} from the "
        f"{m['source']})",
        f"  mass               {r['mass']:.4g}   (95 %: {lo:.4g} .. {_fmt(hi, '.4g')}; the "
        f"run's controller assumed {r['recorded']['mass']:.4g})",
        f"  force bound U      {r['force_bound']:.4g}",
        f"  perturbation       {p['character']}: mean {p['mean']:.3g}, {p['min']:.3g} .. "
        f"{p['max']:.3g}, |xi| <= {p['bound']:.3g}",
        f"                     push along x2 <= {p['push']:.3g}; dissipative: "
        f"{'yes' if p['dissipative'] else 'no'}"
        + ("" if p["directions"] == 2 else " (moved one way only)"),
        "  sliding condition  xi*sign(x2) < U(1 - 1/(2 alpha_eff)),  alpha_eff = "
        "alpha*m_model/m",
    ]
    rc = r["recorded"]["sliding_condition"]
    if rc is not None:
        lines.append(f"  recorded run       alpha {rc['alpha']:g} with m = "
                     f"{r['recorded']['mass']:.4g}: alpha_eff {rc['alpha_eff']:.3g}, margin "
                     f"{rc['margin']:.3g} ({'holds' if rc['holds'] else 'violated'})")
    for name in ("sliding", "fastest"):
        d = rec[name]
        label = f"alpha ({name})"
        if d is None:
            lines.append(f"  {label:<19}none: {rec['sliding_note']}")
            continue
        lines.append(
            f"  {label:<19}{d['alpha']:<6g} predicted settling "
            f"{_fmt(d['predicted_settling_time_s'], '.3f')} s, {d['regime']}; condition "
            f"margin {d['sliding_condition']['margin']:.3g}"
            + ("   <- picked" if r["pick"] == name else ""))
    model = ", ".join(f"{term} " + " ".join(f"{k}={_fmt(v, '.4g') if isinstance(v, float) else v}"
                                            for k, v in d.items())
                      for term, d in p["model"].items()) or "none"
    lines.append(f"  prediction         otsm-sim on m = {r['mass']:.4g}, perturbation {model}, "
                 f"{r['prediction']['integrator']}")
    return "\n".join(lines)


def _public(r: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in r.items() if not k.startswith("_")}


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    except SystemExit as e:
        return int(e.code or 0)
    from otsm_rt.config import ConfigError
    from otsm_tools.trace.mcap_io import TraceError
    from otsm_tools.tune.identify import IdentificationError

    try:
        if not (math.isfinite(args.margin) and 0.0 <= args.margin < 1.0):
            raise _Usage(f"--margin must be in [0, 1), got {args.margin}")
        result = analyse(args.trace, node=args.node, margin=args.margin, source=args.source,
                         pick=args.pick)
    except IdentificationError as exc:
        print(f"{PROG}: {args.trace}: cannot identify the plant: {exc}", file=sys.stderr)
        return EXIT_NOT_IDENTIFIED
    except (TraceError, ConfigError, _Usage, ValueError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.write_config is not None:
        text = config_text(result)
        try:
            args.write_config.parent.mkdir(parents=True, exist_ok=True)
            args.write_config.write_text(text)
        except OSError as exc:
            print(f"{PROG}: error: --write-config {args.write_config}: "
                  f"{exc.strerror or exc}", file=sys.stderr)
            return EXIT_USAGE
        result["config_written"] = str(args.write_config)
    out = _public(result)
    if args.json:
        print(json.dumps(out, allow_nan=False, default=_json_default))
    else:
        print(format_table(out))
        if args.write_config is not None:
            print(f"  config             written to {args.write_config}")
    return EXIT_OK


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON: {type(o).__name__}")


if __name__ == "__main__":
    raise SystemExit(main())
