"""Matched perturbations xi(t, x, v) for the plant m*x'' = u + xi.

Every perturbation has ``.bound`` (a guaranteed sup |xi|, used for the |xi| < U check) and

* ``step(t, x, v, dt) -> xi``: the value to hold over the tick ``[t, t + dt)``.  Call it once
  per tick with non-decreasing ``t``; stateful models (friction, random binary) advance here.
* ``value(t, x, v, dt) -> xi``: the same value *without* advancing any state (a peek).
* ``reset()``: back to the initial state (same seed, same realisation).
* ``batch(n)``: an independent copy that accepts numpy arrays ``x``, ``v`` of N trajectories.
  Time-only perturbations (harmonic, constant, random binary) give every trajectory the same
  realisation -- the same signal a scalar run with the same seed sees -- which makes a sweep a
  paired comparison.  Dahl friction keeps one state per trajectory.

Scalar paths use plain floats and ``math`` (the emulator's 1 ms tick); random numbers are
drawn from a seeded ``numpy.random.Generator`` in chunks, never per tick.
"""

from __future__ import annotations

import bisect
import copy
import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from otsm_rt.config import SWITCHING, BinaryConfig

__all__ = [
    "Perturbation",
    "DahlFriction",
    "DahlFrictionBatch",
    "Harmonic",
    "RandomBinary",
    "Constant",
    "PerturbationSum",
    "build_perturbation",
    "SWITCHING",
]



def _finite(value: Any, name: str, *, positive: bool = False, nonneg: bool = False) -> float:
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if positive and f <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    if nonneg and f < 0.0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return f


class Perturbation:
    """Base class: a time-only, stateless perturbation needs ``value`` only."""

    bound: float = 0.0
    name: str = "perturbation"

    def value(self, t: float, x: Any, v: Any, dt: float) -> Any:  # pragma: no cover
        raise NotImplementedError

    def step(self, t: float, x: Any, v: Any, dt: float) -> Any:
        return self.value(t, x, v, dt)

    def reset(self) -> None:
        """Stateless: nothing to do."""

    def batch(self, n: int) -> Perturbation:
        """Independent copy for N trajectories (time-only: one shared realisation)."""
        c = copy.deepcopy(self)
        c.reset()
        return c

    def __add__(self, other: Perturbation) -> PerturbationSum:
        return PerturbationSum([self, other])


class DahlFriction(Perturbation):
    """Dahl friction: Coulomb friction with continuous presliding, ``xi = -F``.

    Dahl's model ``dF/dx = sigma*(1 - F/Fc*sgn(dx))`` is rate independent, so it is solved in
    the *displacement* domain.  Over a tick that moved the axis by ``dx`` (one direction), the
    exact solution is::

        F = Fc*sgn(dx) + (F0 - Fc*sgn(dx)) * exp(-sigma*|dx|/Fc)

    a convex combination of ``F0`` and ``+-Fc``: it can never overshoot ``+-Fc`` whatever the
    step (unconditionally stable), it saturates at ``Fc*sgn(v)`` for sustained motion, and it
    is continuous through a velocity reversal (no jump at v = 0, unlike signum friction).  The
    force applied over tick k is the one after the displacement up to the start of tick k.

    ``stiffness`` (sigma) is the presliding stiffness, force per unit displacement at F = 0;
    ``coulomb/stiffness`` is the presliding displacement scale.
    """

    name = "friction"

    def __init__(self, coulomb: float, stiffness: float, f0: float = 0.0) -> None:
        self.coulomb = _finite(coulomb, "friction.coulomb", positive=True)
        self.stiffness = _finite(stiffness, "friction.stiffness", positive=True)
        self.f0 = _finite(f0, "friction.f0")
        if abs(self.f0) > self.coulomb:
            raise ValueError(f"friction.f0 must satisfy |f0| <= coulomb, got {f0!r}")
        self.bound = self.coulomb
        self._k = self.stiffness / self.coulomb
        self.reset()

    def reset(self) -> None:
        self.force = self.f0
        self._x_prev: float | None = None

    def _advance(self, x: float) -> float:
        xp = self._x_prev
        if xp is None:
            return self.force
        dx = x - xp
        if dx > 0.0:
            fc = self.coulomb
            return fc + (self.force - fc) * math.exp(-self._k * dx)
        if dx < 0.0:
            fc = -self.coulomb
            return fc + (self.force - fc) * math.exp(self._k * dx)
        return self.force

    def force_after(self, x: float) -> float:
        """Friction force once the axis has moved to ``x`` (no state change)."""
        return self._advance(x)

    def value(self, t: float, x: float, v: float, dt: float) -> float:
        return -self._advance(x)

    def step(self, t: float, x: float, v: float, dt: float) -> float:
        f = self._advance(x)
        if f == f:  # a NaN position must not poison the friction state
            self.force = f
            self._x_prev = x
        return -f

    def batch(self, n: int) -> DahlFrictionBatch:
        return DahlFrictionBatch(n, self.coulomb, self.stiffness, self.f0)


class DahlFrictionBatch(Perturbation):
    """:class:`DahlFriction` for N trajectories (numpy state arrays, preallocated buffers).

    The same arithmetic as the scalar model (``exp(-k*|dx|)`` is ``exp(-k*dx)`` for dx > 0
    and ``exp(k*dx)`` for dx < 0 exactly); only numpy's and libm's ``exp`` may differ in the
    last bit.
    """

    name = "friction"

    def __init__(self, n: int, coulomb: float, stiffness: float, f0: float = 0.0) -> None:
        self.n = int(n)
        self.coulomb = float(coulomb)
        self.stiffness = float(stiffness)
        self.f0 = float(f0)
        self.bound = self.coulomb
        self._k = self.stiffness / self.coulomb
        self._dx = np.empty(self.n)
        self._target = np.empty(self.n)
        self._decay = np.empty(self.n)
        self.reset()

    def reset(self) -> None:
        self.force = np.full(self.n, self.f0)
        self._x_prev: np.ndarray | None = None

    def _advance(self, x: np.ndarray) -> np.ndarray:
        if self._x_prev is None:
            return self.force.copy()
        dx, target, decay = self._dx, self._target, self._decay
        np.subtract(x, self._x_prev, out=dx)
        np.sign(dx, out=target)  # 0 where dx == 0: then f == force exactly (decay == 1)
        target *= self.coulomb
        np.abs(dx, out=decay)
        decay *= -self._k
        np.exp(decay, out=decay)
        f = np.subtract(self.force, target)
        f *= decay
        f += target
        return f

    def value(self, t: float, x: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
        return -self._advance(np.asarray(x, dtype=float))

    def step(self, t: float, x: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        f = self._advance(x)
        if self._x_prev is None:
            self._x_prev = x.copy()
        elif np.isnan(f.sum()):  # a NaN position must not poison the friction state
            ok = ~np.isnan(f)
            np.copyto(self.force, f, where=ok)
            np.copyto(self._x_prev, x, where=ok)
            f[~ok] = self.force[~ok]
            return -f
        else:
            self.force = f  # a fresh array from _advance
            np.copyto(self._x_prev, x)
        return np.negative(f)

    def batch(self, n: int) -> DahlFrictionBatch:
        return DahlFrictionBatch(n, self.coulomb, self.stiffness, self.f0)


class Harmonic(Perturbation):
    """``xi = A*sin(omega*t + phase)`` (e.g. motor cogging / torque ripple)."""

    name = "harmonic"

    def __init__(self, amplitude: float, omega: float, phase: float = 0.0) -> None:
        self.amplitude = _finite(amplitude, "harmonic.amplitude")
        self.omega = _finite(omega, "harmonic.omega")
        self.phase = _finite(phase, "harmonic.phase")
        self.bound = abs(self.amplitude)

    def value(self, t: float, x: Any = 0.0, v: Any = 0.0, dt: float = 0.0) -> float:
        return self.amplitude * math.sin(self.omega * t + self.phase)


class Constant(Perturbation):
    """A constant force (gravity on an inclined axis, a spring pre-load...)."""

    name = "constant"

    def __init__(self, value: float) -> None:
        self.const = _finite(value, "constant.value")
        self.bound = abs(self.const)

    def value(self, t: float, x: Any = 0.0, v: Any = 0.0, dt: float = 0.0) -> float:
        return self.const


class RandomBinary(Perturbation):
    """Random binary signal in ``{-a, +a}``, a deterministic function of time for a seed.

    * ``switching="poisson"``: random telegraph signal -- the sign flips at the events of a
      Poisson process with mean holding time ``hold_s``.
    * ``switching="periodic"``: every ``hold_s`` seconds a fresh value is drawn from
      ``{-a, +a}`` with probability 1/2 each (it may repeat).

    The initial value is drawn too.  Events are generated lazily in chunks from a seeded
    ``numpy.random.Generator``, so the realisation does not depend on dt or on how often
    :meth:`value` is called, and :meth:`step` is O(1) amortised with no per-tick draws.
    """

    name = "binary"
    _CHUNK = 256
    _TRIM = 4096

    def __init__(
        self,
        amplitude: float,
        switching: str = "poisson",
        hold_s: float = BinaryConfig.hold_s,
        seed: int | np.random.SeedSequence | None = None,
    ) -> None:
        self.amplitude = _finite(amplitude, "binary.amplitude")
        if switching not in SWITCHING:
            raise ValueError(
                f"binary.switching must be one of {', '.join(SWITCHING)}, got {switching!r}"
            )
        self.switching = switching
        self.hold_s = _finite(hold_s, "binary.hold_s", positive=True)
        self.bound = abs(self.amplitude)
        self._seed = seed if isinstance(seed, np.random.SeedSequence) else (
            np.random.SeedSequence(seed)
        )
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.Generator(np.random.PCG64(self._seed))
        a = self.amplitude
        v0 = a if self._rng.integers(0, 2) else -a
        # _times[j] is the start of interval j, _vals[j] its value; the first one starts at
        # -inf.  step() drops consumed intervals now and then, so a long-running emulator does
        # not accumulate them (value() can peek from the current interval on).
        self._times: list[float] = [-math.inf]
        self._vals: list[float] = [v0]
        self._cursor = 0
        self._next_k = 1  # periodic: index of the next interval (starts at k*hold_s)
        self._next_t = math.inf
        self._extend()

    def _extend(self) -> None:
        rng = self._rng
        last = self._times[-1]
        last_t = last if math.isfinite(last) else 0.0
        last_v = self._vals[-1]
        n = self._CHUNK
        if self.switching == "poisson":
            times = last_t + np.cumsum(rng.exponential(self.hold_s, n))
            signs = np.where(np.arange(1, n + 1) % 2 == 1, -1.0, 1.0)
            vals = (last_v * signs).tolist()
        else:
            k0 = self._next_k
            times = self.hold_s * np.arange(k0, k0 + n, dtype=float)
            self._next_k = k0 + n
            vals = np.where(rng.integers(0, 2, n) == 1, self.amplitude, -self.amplitude).tolist()
        self._times.extend(times.tolist())
        self._vals.extend(vals)
        self._next_t = self._times[self._cursor + 1]

    def value(self, t: float, x: Any = 0.0, v: Any = 0.0, dt: float = 0.0) -> float:
        if not t == t:
            raise ValueError("binary perturbation evaluated at t = NaN")
        if t < self._times[0]:
            raise ValueError(f"binary perturbation: t = {t} is before the retained history")
        while t >= self._times[-1]:
            self._extend()
        j = bisect.bisect_right(self._times, t) - 1
        return self._vals[j]

    def step(self, t: float, x: Any = 0.0, v: Any = 0.0, dt: float = 0.0) -> float:
        """O(1) amortised; ``t`` must not decrease between calls (use :meth:`value` to peek)."""
        if t >= self._next_t:
            times = self._times
            while t >= times[-1]:
                self._extend()
            j = self._cursor + 1
            while times[j + 1] <= t:
                j += 1
            if j >= self._TRIM:
                del times[:j]
                del self._vals[:j]
                j = 0
            self._cursor = j
            self._next_t = times[j + 1]
        return self._vals[self._cursor]

    def switch_times(self, until: float) -> list[float]:
        """Event times in ``(start of the current interval, until]`` (for tests and plots)."""
        while until >= self._times[-1]:
            self._extend()
        return [t for t in self._times[1:] if t <= until]


class PerturbationSum(Perturbation):
    """Sum of perturbations; ``bound`` is the sum of the bounds (a guaranteed sup)."""

    name = "sum"

    def __init__(self, terms: Iterable[Perturbation]) -> None:
        flat: list[Perturbation] = []
        for p in terms:
            if isinstance(p, PerturbationSum):
                flat.extend(p.terms)
            else:
                flat.append(p)
        self.terms: tuple[Perturbation, ...] = tuple(flat)
        self.bound = math.fsum(p.bound for p in self.terms)
        self.name = "+".join(p.name for p in self.terms) or "none"

    def value(self, t: float, x: Any, v: Any, dt: float) -> Any:
        total: Any = 0.0
        for p in self.terms:
            total = total + p.value(t, x, v, dt)
        return total

    def step(self, t: float, x: Any, v: Any, dt: float) -> Any:
        total: Any = 0.0
        for p in self.terms:
            total = total + p.step(t, x, v, dt)
        return total

    def reset(self) -> None:
        for p in self.terms:
            p.reset()

    def batch(self, n: int) -> PerturbationSum:
        return PerturbationSum([p.batch(n) for p in self.terms])


def build_perturbation(cfgs: Sequence[Any], seed: int | None = None) -> PerturbationSum:
    """Build the sum of the configured terms (``FrictionConfig``, ``HarmonicConfig``,
    ``BinaryConfig``, ``ConstantConfig`` from :mod:`otsm_rt.config`; an empty sequence is the
    unperturbed plant).

    Random terms use their own ``seed`` if set, else a stream derived from ``(seed, index)``
    so that two binary terms are independent and adding a term does not change the others.
    ``seed=None`` (and no per-term seed) draws fresh OS entropy: not reproducible.
    """
    terms: list[Perturbation] = []
    for idx, cfg in enumerate(cfgs):
        kind = type(cfg).__name__
        if kind == "FrictionConfig":
            model = getattr(cfg, "model", "dahl")
            if model != "dahl":
                raise ValueError(f"friction.model must be 'dahl', got {model!r}")
            terms.append(DahlFriction(cfg.coulomb, cfg.stiffness))
        elif kind == "HarmonicConfig":
            terms.append(Harmonic(cfg.amplitude, cfg.omega, getattr(cfg, "phase", 0.0)))
        elif kind == "BinaryConfig":
            own = getattr(cfg, "seed", None)
            if own is not None:
                ss = np.random.SeedSequence(own)
            elif seed is not None:
                ss = np.random.SeedSequence([int(seed), idx])
            else:
                ss = np.random.SeedSequence()
            terms.append(RandomBinary(cfg.amplitude, cfg.switching, cfg.hold_s, ss))
        elif kind == "ConstantConfig":
            terms.append(Constant(cfg.value))
        else:
            raise TypeError(f"unknown perturbation config type {kind}")
    return PerturbationSum(terms)
