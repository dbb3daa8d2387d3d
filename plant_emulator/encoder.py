"""Encoder model: what the controller actually gets to see of the plant state.

Per sample (one per tick):

1. position noise: ``x + N(0, position_noise)`` (electrical noise dithers the quantiser);
2. quantisation: ``round(x*counts_per_unit)/counts_per_unit`` (None: no quantisation);
3. velocity, one of

   * ``"true"``: the plant's velocity;
   * ``"difference"``: backward difference of the quantised position over the tick,
     ``(p_k - p_(k-1))/dt`` -- what a drive without a velocity sensor computes; the first
     sample reports 0 (no previous position yet);
   * ``"filtered"``: that difference through a first-order low-pass with time constant
     ``filter_tau_s``, discretised exactly (``y += (1 - exp(-dt/tau))*(d - y)``, stable for
     any dt), starting from 0;

4. velocity noise: ``+ N(0, velocity_noise)``.

Noise comes from a seeded ``numpy.random.Generator``, drawn in chunks (never a numpy call per
sample on the scalar path).  Non-finite positions pass through unquantised so the codec can
reject them (NOT_FINITE) instead of this model crashing.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from otsm_rt.config import VELOCITY_SOURCES, EncoderConfig

__all__ = ["VELOCITY_SOURCES", "Encoder", "EncoderBatch"]

_CHUNK = 4096


def _validate(
    counts_per_unit: float | None,
    velocity: str,
    filter_tau_s: float,
    position_noise: float,
    velocity_noise: float,
) -> None:
    if counts_per_unit is not None and not (
        math.isfinite(counts_per_unit) and counts_per_unit > 0.0
    ):
        raise ValueError(f"encoder.counts_per_unit must be > 0 or None, got {counts_per_unit!r}")
    if velocity not in VELOCITY_SOURCES:
        raise ValueError(
            f"encoder.velocity must be one of {', '.join(VELOCITY_SOURCES)}, got {velocity!r}"
        )
    if not (math.isfinite(filter_tau_s) and filter_tau_s > 0.0):
        raise ValueError(f"encoder.filter_tau_s must be > 0, got {filter_tau_s!r}")
    for name, v in (("position_noise", position_noise), ("velocity_noise", velocity_noise)):
        if not (math.isfinite(v) and v >= 0.0):
            raise ValueError(f"encoder.{name} must be >= 0, got {v!r}")


def _seed_sequence(seed: Any) -> np.random.SeedSequence:
    if isinstance(seed, np.random.SeedSequence):
        return seed
    # a fixed spawn key keeps the encoder's stream apart from the perturbations' streams
    return np.random.SeedSequence(seed, spawn_key=(0x454E43,)) if seed is not None else (
        np.random.SeedSequence()
    )


class Encoder:
    """Scalar encoder model (the emulator's per-tick path: plain floats)."""

    def __init__(
        self,
        counts_per_unit: float | None = None,
        velocity: str = "true",
        filter_tau_s: float = EncoderConfig.filter_tau_s,
        position_noise: float = 0.0,
        velocity_noise: float = 0.0,
        seed: Any = None,
    ) -> None:
        _validate(counts_per_unit, velocity, filter_tau_s, position_noise, velocity_noise)
        self.counts_per_unit = None if counts_per_unit is None else float(counts_per_unit)
        self.velocity = velocity
        self.filter_tau_s = float(filter_tau_s)
        self.position_noise = float(position_noise)
        self.velocity_noise = float(velocity_noise)
        self._seed = _seed_sequence(seed)
        self._noisy = self.position_noise > 0.0 or self.velocity_noise > 0.0
        self.reset()

    @classmethod
    def from_config(cls, cfg: Any, seed: Any = None) -> Encoder:
        """From an ``EncoderConfig``; ``seed`` is the plant seed."""
        return cls(
            cfg.counts_per_unit,
            cfg.velocity,
            cfg.filter_tau_s,
            cfg.position_noise,
            cfg.velocity_noise,
            seed,
        )

    @property
    def ideal(self) -> bool:
        """True if the measurement is exactly the state (no quantisation, noise or estimate)."""
        return self.counts_per_unit is None and self.velocity == "true" and not self._noisy

    def reset(self) -> None:
        self._rng = np.random.Generator(np.random.PCG64(self._seed))
        self._noise: list[float] = []
        self._p_prev: float | None = None
        self._y = 0.0
        self._beta_dt = -1.0
        self._beta = 0.0

    def _normal(self) -> float:
        if not self._noise:
            self._noise = self._rng.standard_normal(_CHUNK).tolist()
            self._noise.reverse()
        return self._noise.pop()

    def quantise(self, x: float) -> float:
        cpu = self.counts_per_unit
        if cpu is None or not math.isfinite(x):
            return x
        c = x * cpu
        if not math.isfinite(c):
            return x
        return math.floor(c + 0.5) / cpu

    def measure(self, x: float, v: float, dt: float) -> tuple[float, float]:
        """One sample of the true state ``(x, v)``; ``dt`` is the time since the last sample."""
        if self.position_noise > 0.0:
            x = x + self.position_noise * self._normal()
        p = self.quantise(x) if self.counts_per_unit is not None else x
        mode = self.velocity
        if mode == "true":
            vm = v
        else:
            pp = self._p_prev
            d = 0.0 if pp is None else (p - pp) / dt
            self._p_prev = p
            if mode == "difference":
                vm = d
            else:
                if dt != self._beta_dt:
                    self._beta = -math.expm1(-dt / self.filter_tau_s)
                    self._beta_dt = dt
                self._y += self._beta * (d - self._y)
                vm = self._y
        if self.velocity_noise > 0.0:
            vm = vm + self.velocity_noise * self._normal()
        return p, vm

    def batch(self, n: int) -> EncoderBatch:
        return EncoderBatch(
            n,
            self.counts_per_unit,
            self.velocity,
            self.filter_tau_s,
            self.position_noise,
            self.velocity_noise,
            self._seed,
        )


class EncoderBatch:
    """The same model for N trajectories (numpy).  Noise streams are independent per
    trajectory (drawn as an (N,) vector per sample), so with noise a batch row is statistically,
    not bitwise, equal to a scalar run; without noise it is identical."""

    def __init__(
        self,
        n: int,
        counts_per_unit: float | None = None,
        velocity: str = "true",
        filter_tau_s: float = EncoderConfig.filter_tau_s,
        position_noise: float = 0.0,
        velocity_noise: float = 0.0,
        seed: Any = None,
    ) -> None:
        _validate(counts_per_unit, velocity, filter_tau_s, position_noise, velocity_noise)
        self.n = int(n)
        self.counts_per_unit = None if counts_per_unit is None else float(counts_per_unit)
        self.velocity = velocity
        self.filter_tau_s = float(filter_tau_s)
        self.position_noise = float(position_noise)
        self.velocity_noise = float(velocity_noise)
        self._seed = _seed_sequence(seed)
        self.reset()

    @property
    def ideal(self) -> bool:
        return (
            self.counts_per_unit is None
            and self.velocity == "true"
            and self.position_noise == 0.0
            and self.velocity_noise == 0.0
        )

    def reset(self) -> None:
        self._rng = np.random.Generator(np.random.PCG64(self._seed))
        self._p_prev: np.ndarray | None = None
        self._y = np.zeros(self.n)

    def measure(self, x: np.ndarray, v: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        if self.ideal:
            return x, v
        if self.position_noise > 0.0:
            x = x + self.position_noise * self._rng.standard_normal(self.n)
        cpu = self.counts_per_unit
        if cpu is not None:
            with np.errstate(invalid="ignore", over="ignore"):
                c = x * cpu
                q = np.floor(c + 0.5) / cpu
            p = np.where(np.isfinite(c), q, x)
        else:
            p = np.array(x, dtype=float, copy=True)
        if self.velocity == "true":
            vm = v
        else:
            d = np.zeros(self.n) if self._p_prev is None else (p - self._p_prev) / dt
            self._p_prev = p
            if self.velocity == "difference":
                vm = d
            else:
                beta = -math.expm1(-dt / self.filter_tau_s)
                self._y += beta * (d - self._y)
                vm = self._y.copy()
        if self.velocity_noise > 0.0:
            vm = vm + self.velocity_noise * self._rng.standard_normal(self.n)
        return p, vm
