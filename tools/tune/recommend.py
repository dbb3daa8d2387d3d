"""From an identified plant to alpha: the perturbed sliding condition and the simulator.

Two recommendations, each with the settling time and regime ``otsm-sim`` predicts for the
identified plant (the recorded move: same start, same set point, the identified mass and
perturbation model, the recorded emulator's integrator and encoder when the trace has them):

* **sliding** -- the smallest alpha whose sliding condition (:mod:`otsm_tools.sim.condition`)
  holds with ``margin * U`` to spare against the largest push the run showed, at the upper end
  of the mass's 95 % interval (a heavier axis than estimated lowers alpha_eff).  Robust: the
  sliding mode rejects the perturbation as it comes, whatever its phase.
* **fastest** -- the alpha on a grid that minimises the predicted settling time (for a random
  perturbation: the median over several realisations).  It may twist: it is tuned to the
  perturbation as identified, not to a worst case.

The controller these describe uses the identified mass (the written config carries it), so
alpha keeps its meaning from the paper instead of absorbing a model error.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from otsm_tools.sim.condition import SlidingCondition, alpha_for, condition
from otsm_tools.tune.identify import Identification

__all__ = ["Prediction", "Recommendation", "ALPHA_GRID", "DEFAULT_MARGIN", "RANDOM_SEEDS",
           "config_mass", "identified_scenario", "predict", "recommend"]

DEFAULT_MARGIN = 0.1  # of U, in the sliding condition
ALPHA_GRID = tuple(float(a) for a in np.round(np.r_[np.linspace(0.3, 1.0, 15),
                                                    np.linspace(1.1, 2.0, 10)], 4))
RANDOM_SEEDS = 8  # realisations of a random (binary) perturbation per prediction
SETTLE_TOL = 1e-2  # the settling band |x1| < tol, as otsm-sim and otsm-bench report


@dataclass(frozen=True)
class Prediction:
    """What the simulator predicts for one alpha on the identified plant."""

    alpha: float
    settling_time_s: float | None  # median over the realisations; None: does not settle
    settling_range_s: tuple[float | None, float | None]
    regime: str | None
    switches: int
    condition: SlidingCondition

    def to_dict(self) -> dict[str, Any]:
        return {"alpha": self.alpha, "predicted_settling_time_s": self.settling_time_s,
                "predicted_settling_range_s": list(self.settling_range_s),
                "regime": self.regime, "switches": self.switches,
                "sliding_condition": self.condition.to_dict()}


@dataclass(frozen=True)
class Recommendation:
    sliding: Prediction | None
    sliding_note: str  # why there is none, or what it guarantees
    fastest: Prediction
    margin: float  # force units
    mass_upper: float
    scenario: Any  # the identified plant as a Scenario (alpha of the sliding pick, or fastest)

    @property
    def chosen(self) -> Prediction:
        return self.sliding if self.sliding is not None else self.fastest


def config_mass(mass: float) -> float:
    """The identified mass as the config carries it (4 significant digits): the prediction
    runs the controller the written config describes."""
    return float(f"{mass:.4g}")


def identified_scenario(ident: Identification, controller: Any, plant: Any = None, *,
                        duration_s: float | None = None) -> Any:
    """A :class:`otsm_rt.config.Scenario` of the identified plant under ``controller`` (a
    ControllerConfig; its mass and bound are replaced by the identified ones).  ``plant``: the
    recorded emulator config, for its integrator, encoder and period (else ZOH, ideal encoder,
    the controller's period)."""
    from otsm_rt import config

    c = config.to_dict(controller)
    c["mass"] = config_mass(ident.mass)
    c["force_bound"] = ident.force_bound
    p = config.to_dict(plant) if plant is not None else {"integrator": "zoh"}
    p.pop("faults", None)
    p.update({"axis": {"node_id": controller.node_id}, "mass": ident.mass,
              "force_bound": ident.force_bound,
              "initial": {"position": ident.x0, "velocity": ident.v0},
              "perturbation": {k: dict(v) for k, v in ident.perturbation.model.items()},
              "debug_frames": False})
    if plant is None:
        p["period_us"] = c["period_us"]
    t_opt = 2.0 * math.sqrt(ident.mass * abs(ident.x0 - controller.setpoint.position)
                            / ident.force_bound)
    dur = duration_s if duration_s is not None else max(ident.duration_s, 4.0 * t_opt, 0.5)
    d = {"name": "identified", "description": "otsm-tune: the identified plant",
         "duration_s": round(dur, 3), "controller": c, "plant": p}
    try:
        return config.scenario_from_dict(d)
    except config.ConfigError:  # |xi| >= U as identified: simulate it all the same
        p["allow_unbounded_perturbation"] = True
        return config.scenario_from_dict(d)


def _random(scenario: Any) -> bool:
    return any(t.term == "binary" for t in scenario.plant.perturbations)


def _with_seed(scenario: Any, seed: int) -> Any:
    terms = tuple(dataclasses.replace(t, seed=seed) if t.term == "binary" else t
                  for t in scenario.plant.perturbations)
    return dataclasses.replace(scenario, plant=dataclasses.replace(
        scenario.plant, perturbations=terms, seed=seed))


def _seeds(scenario: Any) -> list[Any]:
    return ([_with_seed(scenario, s) for s in range(RANDOM_SEEDS)] if _random(scenario)
            else [scenario])


def _cond(scenario: Any, alpha: float, push: float) -> SlidingCondition:
    c, p = scenario.controller, scenario.plant
    return condition(alpha, push, model_mass=c.mass, plant_mass=p.mass,
                     force_bound=c.force_bound, plant_force_bound=p.force_bound)


def _summarise(alpha: float, settles: list[float | None], regimes: list[str | None],
               switches: list[int], cond: SlidingCondition) -> Prediction:
    vals = [math.inf if s is None else s for s in settles]
    med = float(np.median(vals))
    lo, hi = min(vals), max(vals)
    fin = [r for r in regimes if r is not None]
    regime = max(set(fin), key=fin.count) if fin else None
    return Prediction(alpha=float(alpha), settling_time_s=med if math.isfinite(med) else None,
                      settling_range_s=(lo if math.isfinite(lo) else None,
                                        hi if math.isfinite(hi) else None),
                      regime=regime, switches=int(np.median(switches)), condition=cond)


def predict(scenario: Any, alpha: float, push: float) -> Prediction:
    """Run ``otsm-sim``'s engine on ``scenario`` with ``alpha`` (each realisation of a random
    perturbation) and summarise."""
    from otsm_tools.sim.engine import metrics, simulate, with_alpha

    settles, regimes, sw = [], [], []
    for sc in _seeds(with_alpha(scenario, alpha)):
        m = metrics(simulate(sc), tol=SETTLE_TOL)
        settles.append(m["settling_time_s"])
        regimes.append(m["regime"])
        sw.append(m["switches"])
    return _summarise(alpha, settles, regimes, sw, _cond(scenario, alpha, push))


def _sweep(scenario: Any, alphas: tuple[float, ...], push: float) -> list[Prediction]:
    from otsm_tools.sim.engine import batch_metrics, simulate_batch, with_alpha

    base = with_alpha(scenario, alphas[0])
    rows_per_seed = [batch_metrics(simulate_batch(sc, alphas=alphas, tol=SETTLE_TOL,
                                                  record=False))
                     for sc in _seeds(base)]
    out = []
    for i, a in enumerate(alphas):
        rows = [r[i] for r in rows_per_seed]
        out.append(_summarise(a, [r["settling_time_s"] for r in rows],
                              [r["regime"] for r in rows], [r["switches"] for r in rows],
                              _cond(scenario, a, push)))
    return out


def _ceil(a: float, digits: int = 3) -> float:
    q = 10.0**digits
    return math.ceil(a * q - 1e-9) / q


def recommend(ident: Identification, controller: Any, plant: Any = None, *,
              margin: float = DEFAULT_MARGIN, alphas: tuple[float, ...] = ALPHA_GRID,
              duration_s: float | None = None) -> Recommendation:
    """Both recommendations for ``ident`` under ``controller`` (see the module doc)."""
    scenario = identified_scenario(ident, controller, plant, duration_s=duration_s)
    push = ident.perturbation.push
    U = ident.force_bound
    m_hi = ident.mass_ci95[1]
    ratio = m_hi / ident.mass if math.isfinite(m_hi) else math.inf
    a_slide = (alpha_for(push, force_bound=U, margin=margin * U, mass_ratio=ratio)
               if math.isfinite(ratio) else None)
    if a_slide is None:
        note = ("no alpha keeps sliding: the perturbation pushes along the velocity with "
                f"{push:.3g}, within {margin * U:.3g} of U = {U:.3g}" if math.isfinite(ratio)
                else "the mass is too uncertain (its 95 % interval is unbounded) to promise "
                     "sliding")
        sliding = None
    else:
        a_slide = _ceil(a_slide)
        sliding = predict(scenario, a_slide, push)
        note = (f"xi*sign(x2) <= {push:.3g} (the largest push seen) stays {margin * U:.3g} "
                f"below the threshold U(1 - 1/(2 alpha_eff)) for m up to {m_hi:.4g}")
    grid = _sweep(scenario, tuple(alphas), push)
    fastest = min(grid, key=lambda p: (math.inf if p.settling_time_s is None
                                       else p.settling_time_s, p.alpha))
    fastest = predict(scenario, fastest.alpha, push)  # the exact per-step run, as otsm-sim
    return Recommendation(sliding=sliding, sliding_note=note, fastest=fastest,
                          margin=margin * U, mass_upper=m_hi, scenario=scenario)
