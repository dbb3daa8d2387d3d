"""The plant m*x'' = u + xi, advanced one sampling tick at a time.

Sampled-data semantics: the commanded force ``u`` (clamped to the actuator bound) and the
perturbation ``xi`` are held constant over the tick ``[t, t + dt)``.

* ``integrator="zoh"``: the *exact* solution for a constant force over the tick,
  ``x += v*dt + a*dt**2/2``, ``v += a*dt`` (``a = (u + xi)/m``).  This is what a real axis
  driven by a zero-order-hold amplifier does, independent of dt.
* ``integrator="euler"``: forward Euler ``x += v*dt``, ``v += a*dt`` -- the paper's numerical
  examples (1 kHz, "first-order Euler"), kept so the reference figures can be reproduced.

:class:`Plant` is the scalar version (plain floats; the emulator's 1 ms tick), and
:class:`PlantBatch` advances N independent axes with numpy (the batch simulator).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from otsm_rt.config import INTEGRATORS

__all__ = ["INTEGRATORS", "Plant", "PlantBatch", "clamp_force"]



def _check(mass: float, force_bound: float, integrator: str) -> tuple[float, float]:
    m = float(mass)
    fb = float(force_bound)
    if not (math.isfinite(m) and m > 0.0):
        raise ValueError(f"mass must be finite and > 0, got {mass!r}")
    if not (math.isfinite(fb) and fb > 0.0):
        raise ValueError(f"force_bound must be finite and > 0, got {force_bound!r}")
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {', '.join(INTEGRATORS)}, got {integrator!r}")
    return m, fb


def clamp_force(u: float, force_bound: float) -> float:
    """Actuator saturation: clamp to [-bound, bound]; a NaN command produces no force."""
    if u > force_bound:
        return force_bound
    if u < -force_bound:
        return -force_bound
    if u != u:
        return 0.0
    return u


class Plant:
    """One axis: state ``(x, v)``, time ``t``; :meth:`step` applies one tick."""

    __slots__ = ("mass", "force_bound", "integrator", "x", "v", "t", "_zoh", "_inv_m")

    def __init__(
        self,
        mass: float,
        force_bound: float,
        x0: float = 0.0,
        v0: float = 0.0,
        integrator: str = "zoh",
    ) -> None:
        self.mass, self.force_bound = _check(mass, force_bound, integrator)
        self.integrator = integrator
        self._zoh = integrator == "zoh"
        self._inv_m = 1.0 / self.mass
        self.reset(x0, v0)

    @classmethod
    def from_config(cls, cfg: Any) -> Plant:
        """From a ``PlantConfig`` (mass, force_bound, initial_*, integrator)."""
        return cls(
            cfg.mass, cfg.force_bound, cfg.initial_position, cfg.initial_velocity, cfg.integrator
        )

    def reset(self, x0: float = 0.0, v0: float = 0.0, t0: float = 0.0) -> None:
        self.x = float(x0)
        self.v = float(v0)
        self.t = float(t0)

    def step(self, u: float, xi: float, dt: float) -> float:
        """Advance one tick with command ``u`` and perturbation ``xi``; return the applied force.

        A non-finite ``xi`` is a modelling bug and is not silently absorbed: it propagates
        into the state, where the controller (NaN -> u = 0) and the codec (NOT_FINITE) see it.
        """
        fb = self.force_bound
        if u > fb:
            u = fb
        elif u < -fb:
            u = -fb
        elif u != u:
            u = 0.0
        a = (u + xi) * self._inv_m
        v = self.v
        if self._zoh:
            self.x += (v + a * (0.5 * dt)) * dt
        else:
            self.x += v * dt
        self.v = v + a * dt
        self.t += dt
        return u


class PlantBatch:
    """N independent axes with the same mass, bound and integrator (numpy, in place)."""

    def __init__(
        self,
        mass: float,
        force_bound: float,
        x0: Any,
        v0: Any = 0.0,
        integrator: str = "zoh",
    ) -> None:
        self.mass, self.force_bound = _check(mass, force_bound, integrator)
        self.integrator = integrator
        x0 = np.atleast_1d(np.asarray(x0, dtype=float))
        self.x = x0.copy()
        self.v = np.broadcast_to(np.asarray(v0, dtype=float), x0.shape).copy()
        self.n = self.x.size
        self.t = 0.0
        self._u = np.empty(self.n)
        self._a = np.empty(self.n)
        self._d = np.empty(self.n)
        self._inv_m = 1.0 / self.mass

    def step(self, u: np.ndarray, xi: Any, dt: float) -> np.ndarray:
        """Advance every axis one tick; returns the applied (clamped) force array (a view)."""
        ua = self._u
        np.clip(u, -self.force_bound, self.force_bound, out=ua)
        np.copyto(ua, 0.0, where=np.isnan(ua))
        self.step_trusted(ua, xi, dt)
        return ua

    def step_trusted(self, ua: np.ndarray, xi: Any, dt: float, negated: bool = False) -> None:
        """:meth:`step` for a force the caller knows is finite and within the bound (the batch
        simulator's relay output): no clamp.  ``negated=True``: ``ua`` holds ``-u``; since
        ``u + xi == xi - (-u)`` exactly in IEEE arithmetic the result is bit-identical."""
        a = self._a
        if negated:
            np.subtract(xi, ua, out=a)
        else:
            np.add(ua, xi, out=a)
        a *= self._inv_m
        # same operations in the same order as Plant.step, so both are bit-identical
        d = self._d
        if self.integrator == "zoh":
            np.multiply(a, 0.5 * dt, out=d)
            d += self.v
            d *= dt
        else:
            np.multiply(self.v, dt, out=d)
        self.x += d
        a *= dt
        self.v += a
        self.t += dt
