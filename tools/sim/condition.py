"""The perturbed sliding condition of OTSM, the one place it is written down.

For ``m_p*x'' = u + xi`` under ``s = x1 + alpha*m_c/U_c * x2|x2|``, ``u = -U_c sign(s)`` (applied
clipped to the plant's bound, ``U_a = min(U_c, U_p)``) the derivative of s is
``s' = x2 + 2*alpha*(m_c/m_p)*|x2|*(u + xi)/U_c``.  On the branch of the curve the trajectory
slides along (x2 keeps its sign there), ``s*s' < 0`` on both sides of ``s = 0`` holds iff

    xi * sign(x2)  <  U_a - U_c / (2*alpha_eff),      alpha_eff = alpha * m_c / m_p

-- for a matched model ``xi*sign(x2) < U*(1 - 1/(2*alpha))``: the part of the perturbation that
pushes *along* the velocity must stay below that threshold.  Without perturbation it is the
paper's alpha > 0.5; a perturbation bounded by |xi| = U/2 needs alpha > 1; Coulomb friction
``xi = -Fc*sign(x2)`` (dissipative: it only ever brakes) relaxes it to
``alpha > 1/(2*(1 + Fc/U))`` = 1/3 for Fc = U/2.  A model mass m_c below the true m_p scales
alpha down (a run with m_p = 2 m_c is the matched run with alpha/2).

``push`` is the perturbation's worst ``xi*sign(x2)`` while the trajectory approaches along one
branch: for the shipped terms ``-coulomb`` (friction saturates against the motion),
``|amplitude|`` (harmonic, binary) and ``|value|`` (a constant load pushes along one of the two
branches); a sum adds them.  The *margin* is threshold minus push (force units): positive means
the sliding mode exists on the whole approach, whatever the phase of the perturbation.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

__all__ = ["SlidingCondition", "alpha_for", "condition", "push_of_terms", "threshold",
           "scenario_condition"]


def threshold(alpha: float, *, model_mass: float, plant_mass: float | None = None,
              force_bound: float, plant_force_bound: float | None = None) -> float:
    """``U_a - U_c/(2*alpha_eff)``: the largest ``xi*sign(x2)`` a sliding mode survives."""
    m_p = model_mass if plant_mass is None else plant_mass
    u_a = force_bound if plant_force_bound is None else min(force_bound, plant_force_bound)
    alpha_eff = alpha * model_mass / m_p
    return u_a - force_bound / (2.0 * alpha_eff)


def alpha_for(push: float, *, force_bound: float, plant_force_bound: float | None = None,
              margin: float = 0.0, mass_ratio: float = 1.0) -> float | None:
    """The smallest alpha whose threshold exceeds ``push + margin`` (force units) for a model
    mass ``mass_ratio`` times too small (m_p/m_c): ``U_c*ratio / (2*(U_a - push - margin))``;
    None when no alpha can (``push + margin >= U_a``)."""
    u_a = force_bound if plant_force_bound is None else min(force_bound, plant_force_bound)
    room = u_a - push - margin
    if not room > 0.0:
        return None
    return force_bound * mass_ratio / (2.0 * room)


def push_of_terms(terms: Any) -> float:
    """Worst ``xi*sign(x2)`` along a branch for config perturbation terms (see module doc)."""
    push = 0.0
    for t in terms:
        push += -t.coulomb if t.term == "friction" else t.bound
    return push


@dataclass(frozen=True)
class SlidingCondition:
    """One evaluation of the condition (force units); ``to_dict`` for ``--json``."""

    alpha: float
    alpha_eff: float
    threshold: float
    push: float
    margin: float
    holds: bool
    alpha_min: float | None  # the smallest alpha for this push and model mismatch (margin 0)

    def to_dict(self) -> dict[str, Any]:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in asdict(self).items()}


def condition(alpha: float, push: float, *, model_mass: float, plant_mass: float | None = None,
              force_bound: float, plant_force_bound: float | None = None) -> SlidingCondition:
    """The condition for ``alpha`` against a perturbation that pushes at most ``push``."""
    m_p = model_mass if plant_mass is None else plant_mass
    thr = threshold(alpha, model_mass=model_mass, plant_mass=m_p, force_bound=force_bound,
                    plant_force_bound=plant_force_bound)
    a_min = alpha_for(push, force_bound=force_bound, plant_force_bound=plant_force_bound,
                      mass_ratio=m_p / model_mass)
    return SlidingCondition(alpha=float(alpha), alpha_eff=float(alpha * model_mass / m_p),
                            threshold=thr, push=float(push), margin=thr - push,
                            holds=thr - push > 0.0, alpha_min=a_min)


def scenario_condition(scenario: Any) -> SlidingCondition | None:
    """The condition for a scenario's OTSM law and plant (None for the other laws)."""
    c, p = scenario.controller, scenario.plant
    if c.law.kind != "otsm":
        return None
    return condition(c.law.alpha, push_of_terms(p.perturbations), model_mass=c.mass,
                     plant_mass=p.mass, force_bound=c.force_bound,
                     plant_force_bound=p.force_bound)
