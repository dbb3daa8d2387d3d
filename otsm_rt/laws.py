"""Pure control laws for the perturbed double integrator m*x'' = u + xi, |u| <= U.

Everything here is free of I/O and side effects so that the daemon, the emulator, the offline
simulator and the tests run *the same* code.  Each law exists twice:

* ``Law.control(x1, x2) -> (u, s)``: plain floats and ``math`` only.  This is the daemon's hot
  path (one call per encoder frame), so no numpy, no allocation beyond the returned tuple.
* ``Law.control_array(x1, x2) -> (u, s)``: numpy-vectorised, for the batch simulator and plots.

Conventions, shared by all laws:

* ``x1`` is the position error (measured minus reference, see :func:`shift`), ``x2`` the velocity
  error; the target is the origin.
* ``sign(0) := 0``.  Exactly on the switching surface the commanded force is 0: the origin is
  the only equilibrium of the closed loop, and ``u = 0`` there is the only value that does not
  push the axis away from it.  (The time-optimal bang-bang law is the exception: on its
  switching curve it decelerates, ``u = -U sign(x2)``, which *is* the optimal control there.)
* The output is always in ``{-U, 0, +U}`` (hence inside ``[-U, U]``) and never NaN: a NaN in the
  state makes ``s`` NaN, every comparison with NaN is false, and the output is 0.  ``inf`` states
  are handled the same way (``inf - inf`` is NaN -> 0, otherwise the sign is well defined).

Laws (``C = alpha*m/U``):

* OTSM  ``s = x1 + C*x2*|x2|``, ``u = -U sign(s)``.  ``alpha > 0.5``: terminal sliding mode;
  ``alpha = 0.5``: the time-optimal (Fuller) switching curve; ``0 < alpha < 0.5``: twisting;
  ``alpha -> 0``: the relay harmonic oscillator.
* TSM   ``s = x2 + beta*sqrt(|x1|)*sign(x1)``.  Its derivative contains
  ``beta*x2/(2*sqrt|x1|)``, singular at ``x1 = 0, x2 != 0``; with the pure relay used here the
  *output* stays bounded, but the surface is vertical at ``x1 = 0``, and an ideal sliding mode
  only exists for ``beta**2 < 2*U/m``.
* NTSM  ``s = x1 + x2**(p/q)/beta`` with ``p, q`` positive odd integers, the real odd power
  ``sign(x2)*|x2|**(p/q)`` (no singularity; Feng et al. recommend ``1 < p/q < 2``).
* bang-bang (time optimal) switching curve ``x1 + m/(2U)*x2*|x2| = 0``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import IntEnum
from typing import Any

import numpy as np

__all__ = [
    "Law",
    "OtsmLaw",
    "TsmLaw",
    "NtsmLaw",
    "BangBangLaw",
    "LAW_KINDS",
    "make_law",
    "sign",
    "sign_array",
    "odd_power",
    "otsm_surface",
    "tsm_surface",
    "ntsm_surface",
    "bang_bang_surface",
    "otsm_control",
    "shift",
    "Regime",
    "RegimeTracker",
    "RegimeTrackerBatch",
    "classify_regime",
    "regime_series",
    "DEFAULT_REGIME_WINDOW",
    "DEFAULT_HOLD_FACTOR",
]

LAW_KINDS = ("otsm", "tsm", "ntsm", "bang_bang")


# --------------------------------------------------------------------------------------------
# scalar helpers (hot path: plain floats)
# --------------------------------------------------------------------------------------------
def sign(x: float) -> float:
    """Sign with ``sign(0) = 0`` and ``sign(NaN) = 0`` (a NaN must never command a force)."""
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


def sign_array(x: Any) -> np.ndarray:
    """Vectorised :func:`sign`: 0 at 0 and at NaN."""
    x = np.asarray(x, dtype=float)
    return (x > 0.0).astype(float) - (x < 0.0).astype(float)


def odd_power(x: float, r: float) -> float:
    """Real odd power ``sign(x)*|x|**r``; saturates to +-inf instead of raising on overflow."""
    a = abs(x)
    try:
        y = a**r
    except OverflowError:
        y = math.inf
    if x > 0.0:
        return y
    if x < 0.0:
        return -y
    return 0.0 if x == 0.0 else math.nan


def otsm_surface(x1: float, x2: float, alpha: float, mass: float, force_bound: float) -> float:
    """OTSM sliding variable ``s = x1 + alpha*m/U * x2*|x2|``."""
    return x1 + alpha * mass / force_bound * x2 * abs(x2)


def otsm_control(x1: float, x2: float, alpha: float, mass: float, force_bound: float) -> float:
    """``u = -U sign(s)`` on the OTSM surface (convenience; the daemon uses :class:`OtsmLaw`)."""
    return -force_bound * sign(otsm_surface(x1, x2, alpha, mass, force_bound))


def tsm_surface(x1: float, x2: float, beta: float) -> float:
    """Terminal sliding variable ``s = x2 + beta*sqrt(|x1|)*sign(x1)`` (singular derivative)."""
    return x2 + beta * math.sqrt(abs(x1)) * sign(x1) if x1 == x1 else math.nan


def ntsm_surface(x1: float, x2: float, beta: float, p: int, q: int) -> float:
    """Non-singular terminal sliding variable ``s = x1 + x2**(p/q)/beta`` (real odd power)."""
    return x1 + odd_power(x2, p / q) / beta


def bang_bang_surface(x1: float, x2: float, mass: float, force_bound: float) -> float:
    """Time-optimal switching function ``x1 + m/(2U) * x2*|x2|``."""
    return x1 + 0.5 * mass / force_bound * x2 * abs(x2)


def shift(x: float, v: float, x_ref: float, v_ref: float) -> tuple[float, float]:
    """Set-point shift: the laws regulate the *error* ``(x - x_ref, v - v_ref)`` to the origin."""
    return x - x_ref, v - v_ref


def _require(cond: bool, what: str) -> None:
    if not cond:
        raise ValueError(what)


def _finite_positive(value: Any, name: str) -> float:
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    _require(math.isfinite(f) and f > 0.0, f"{name} must be finite and > 0, got {value!r}")
    return f


# --------------------------------------------------------------------------------------------
# Law objects
# --------------------------------------------------------------------------------------------
class Law:
    """A relay law ``u = -U sign(s(x1, x2))`` with bound ``U`` (``force_bound``).

    Subclasses provide the scalar ``control`` (hot path), ``control_array`` (numpy) and
    ``curve_x1(x2)``: the switching curve ``s = 0`` written as ``x1 = g(x2)`` (for plots).
    """

    kind: str = ""
    alpha: float | None = None

    def __init__(self, mass: float, force_bound: float) -> None:
        self.mass = _finite_positive(mass, "mass")
        self.force_bound = _finite_positive(force_bound, "force_bound")

    # scalar -----------------------------------------------------------------------------
    def surface(self, x1: float, x2: float) -> float:
        return self.control(x1, x2)[1]

    def control(self, x1: float, x2: float) -> tuple[float, float]:  # pragma: no cover
        raise NotImplementedError

    # vectorised -------------------------------------------------------------------------
    def surface_array(self, x1: Any, x2: Any) -> np.ndarray:
        return self.control_array(x1, x2)[1]

    def control_array(self, x1: Any, x2: Any) -> tuple[np.ndarray, np.ndarray]:
        """Default: sign of :meth:`surface_array`; NaN -> 0; always in [-U, U]."""
        s = self._surface_array(np.asarray(x1, dtype=float), np.asarray(x2, dtype=float))
        u = self.force_bound * ((s < 0.0).astype(float) - (s > 0.0).astype(float))
        return u, s

    def _surface_array(self, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def surface_into(
        self, x1: np.ndarray, x2: np.ndarray, out: np.ndarray, scratch: np.ndarray
    ) -> np.ndarray:
        """``s`` into ``out`` (batch simulator); default: allocate and copy."""
        np.copyto(out, self._surface_array(np.asarray(x1, float), np.asarray(x2, float)))
        return out

    def sign_u_at_zero(self, x2: np.ndarray) -> np.ndarray | None:
        """Sign of ``u`` where ``s == 0`` (None: 0, the default for sign(0) := 0)."""
        return None

    def curve_x1(self, x2: Any) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def describe(self) -> str:
        return self.kind


class _ParabolicLaw(Law):
    """Laws whose surface is the parabola ``s = x1 + c*x2|x2|`` (OTSM with c = alpha*m/U, the
    time-optimal curve with c = m/(2U)): one vectorised surface for both."""

    _c: Any

    def _surface_array(self, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore", over="ignore"):
            return x1 + self._c * x2 * np.abs(x2)

    def surface_into(
        self, x1: np.ndarray, x2: np.ndarray, out: np.ndarray, scratch: np.ndarray
    ) -> np.ndarray:
        # the scalar path's operations in its order, (c*x2)*|x2| + x1: bit-identical
        with np.errstate(invalid="ignore", over="ignore"):
            np.abs(x2, out=scratch)
            np.multiply(x2, self._c, out=out)
            out *= scratch
            out += x1
        return out

    def curve_x1(self, x2: Any) -> np.ndarray:
        x2 = np.asarray(x2, dtype=float)
        return -self._c * x2 * np.abs(x2)


class OtsmLaw(_ParabolicLaw):
    """Optimal terminal sliding mode: ``s = x1 + alpha*m/U*x2|x2|``, ``u = -U sign(s)``.

    ``alpha`` may be a numpy array (one value per trajectory) for the vectorised path only.
    """

    kind = "otsm"

    def __init__(self, alpha: Any, mass: float, force_bound: float) -> None:
        super().__init__(mass, force_bound)
        if np.ndim(alpha) == 0:
            self.alpha = _finite_positive(alpha, "alpha")
        else:
            a = np.asarray(alpha, dtype=float)
            _require(bool(np.all(np.isfinite(a) & (a > 0.0))), "alpha must be finite and > 0")
            self.alpha = a  # type: ignore[assignment]
        self._c = self.alpha * self.mass / self.force_bound

    def control(self, x1: float, x2: float) -> tuple[float, float]:
        s = x1 + self._c * x2 * abs(x2)
        if s > 0.0:
            return -self.force_bound, s
        if s < 0.0:
            return self.force_bound, s
        return 0.0, s

    def describe(self) -> str:
        return f"otsm(alpha={self.alpha:g})" if np.ndim(self.alpha) == 0 else "otsm(alpha=[...])"


class BangBangLaw(_ParabolicLaw):
    """Time-optimal bang-bang: switching curve ``x1 + m/(2U) x2|x2| = 0``.

    Off the curve ``u = -U sign(sigma)``; *on* the curve the optimal control decelerates along
    it, ``u = -U sign(x2)``; at the origin ``u = 0``.
    """

    kind = "bang_bang"
    alpha = 0.5

    def __init__(self, mass: float, force_bound: float) -> None:
        super().__init__(mass, force_bound)
        self._c = 0.5 * self.mass / self.force_bound

    def control(self, x1: float, x2: float) -> tuple[float, float]:
        s = x1 + self._c * x2 * abs(x2)
        if s > 0.0:
            return -self.force_bound, s
        if s < 0.0:
            return self.force_bound, s
        if s == 0.0:
            if x2 > 0.0:
                return -self.force_bound, s
            if x2 < 0.0:
                return self.force_bound, s
        return 0.0, s

    def sign_u_at_zero(self, x2: np.ndarray) -> np.ndarray | None:
        return -np.sign(np.nan_to_num(x2, nan=0.0))

    def control_array(self, x1: Any, x2: Any) -> tuple[np.ndarray, np.ndarray]:
        x1 = np.asarray(x1, dtype=float)
        x2 = np.asarray(x2, dtype=float)
        s = self._surface_array(x1, x2)
        on = s == 0.0
        key = np.where(on, -x2, -s)  # NaN stays NaN -> 0
        u = self.force_bound * ((key > 0.0).astype(float) - (key < 0.0).astype(float))
        return u, s



class TsmLaw(Law):
    """Terminal sliding mode ``s = x2 + beta*sqrt(|x1|)*sign(x1)`` (see module doc)."""

    kind = "tsm"

    def __init__(self, beta: float, mass: float, force_bound: float) -> None:
        super().__init__(mass, force_bound)
        self.beta = _finite_positive(beta, "beta")

    def control(self, x1: float, x2: float) -> tuple[float, float]:
        if x1 > 0.0:
            s = x2 + self.beta * math.sqrt(x1)
        elif x1 < 0.0:
            s = x2 - self.beta * math.sqrt(-x1)
        elif x1 == 0.0:
            s = x2
        else:
            s = math.nan
        if s > 0.0:
            return -self.force_bound, s
        if s < 0.0:
            return self.force_bound, s
        return 0.0, s

    def _surface_array(self, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore", over="ignore"):
            return x2 + self.beta * np.sqrt(np.abs(x1)) * np.sign(x1)

    def curve_x1(self, x2: Any) -> np.ndarray:
        x2 = np.asarray(x2, dtype=float)
        return -((x2 / self.beta) ** 2) * np.sign(x2)


class NtsmLaw(Law):
    """Non-singular terminal sliding mode ``s = x1 + x2**(p/q)/beta`` (real odd power)."""

    kind = "ntsm"

    def __init__(self, beta: float, p: int, q: int, mass: float, force_bound: float) -> None:
        super().__init__(mass, force_bound)
        self.beta = _finite_positive(beta, "beta")
        for name, val in (("p", p), ("q", q)):
            _require(
                isinstance(val, (int, np.integer)) and not isinstance(val, bool),
                f"{name} must be an integer, got {val!r}",
            )
            _require(val > 0 and val % 2 == 1, f"{name} must be a positive odd integer, got {val}")
        self.p, self.q = int(p), int(q)
        self._r = self.p / self.q
        self._inv_beta = 1.0 / self.beta

    def control(self, x1: float, x2: float) -> tuple[float, float]:
        a = abs(x2)
        try:
            y = a**self._r
        except OverflowError:
            y = math.inf
        if x2 < 0.0:
            y = -y
        elif x2 != x2:
            y = math.nan
        s = x1 + self._inv_beta * y
        if s > 0.0:
            return -self.force_bound, s
        if s < 0.0:
            return self.force_bound, s
        return 0.0, s

    def _surface_array(self, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore", over="ignore"):
            return x1 + self._inv_beta * np.sign(x2) * np.abs(x2) ** self._r

    def curve_x1(self, x2: Any) -> np.ndarray:
        x2 = np.asarray(x2, dtype=float)
        return -self._inv_beta * np.sign(x2) * np.abs(x2) ** self._r


def make_law(law_cfg: Any, mass: float, force_bound: float) -> Law:
    """Build a :class:`Law` from a ``LawConfig`` (``kind, alpha, beta, p, q``).

    ``mass`` and ``force_bound`` are the *controller's* model of the plant (they shape the
    surface; they are not tuning knobs).  Raises ``ValueError`` naming the bad parameter.
    """
    kind = getattr(law_cfg, "kind", None)
    if kind == "otsm":
        return OtsmLaw(law_cfg.alpha, mass, force_bound)
    if kind == "bang_bang":
        return BangBangLaw(mass, force_bound)
    if kind == "tsm":
        return TsmLaw(law_cfg.beta, mass, force_bound)
    if kind == "ntsm":
        return NtsmLaw(law_cfg.beta, law_cfg.p, law_cfg.q, mass, force_bound)
    raise ValueError(f"law kind must be one of {', '.join(LAW_KINDS)}, got {kind!r}")


# --------------------------------------------------------------------------------------------
# Regime classification
# --------------------------------------------------------------------------------------------
class Regime(IntEnum):
    UNKNOWN = 0
    REACHING = 1
    SLIDING = 2
    TWISTING = 3


DEFAULT_REGIME_WINDOW = 100
"""Samples (0.1 s at 1 kHz).  A sliding mode must show a ``u`` switch at least this often."""

DEFAULT_HOLD_FACTOR = 2.0
"""How far |s| may grow past the step that crossed zero and still count as "held near 0"."""

# Definitions (one "segment" = the samples from one zero crossing of s to the next).
#
# * A *crossing* is a change between non-zero signs of s (zeros are skipped, NaN ignored).
#   The crossing step d = |s_k - s_(k-1)| is the one-tick motion of s across the surface,
#   bounded by |s'|*dt; it is the natural, unit-free scale of "near 0" for a sampled loop.
# * A segment is *held* while |s| <= max(hold_factor*d, s_floor).  In an ideal discrete sliding
#   mode |s| is at most d right after the crossing and then moves back towards 0 (s*s' < 0
#   on both sides), so the peak is <= d; hold_factor = 2 leaves room for noise, the O(dt^2)
#   term of the discrete update and a perturbation that changes within a tick.  A trajectory
#   that leaves the surface after crossing (twisting, or a perturbation kick) grows |s| by
#   orders of magnitude beyond d.  s_floor is an absolute floor (e.g. the encoder resolution
#   mapped to s) below which s is on the surface whatever the crossing step was.
# * REACHING:  no crossing yet; or, after a departure, s is one-signed, |s| is decreasing and
#   the segment is already longer than the previous one (not a shrinking twist).
# * SLIDING:   the segment is held and u switched within the last `window` samples, i.e. the
#   switching runs at a rate >= 1/window (at alpha = 0.6 a sliding OTSM switches every ~6
#   ticks, at alpha = 1 every ~2).  A held segment without any switch in the window (the
#   alpha = 0.5 ride along the time-optimal curve) is UNKNOWN: neither sliding nor twisting.
# * TWISTING:  the segment departed, the previous departed segment was not longer than the
#   one before it, and this one is (so far) not longer than the previous: crossings with
#   shrinking gaps, i.e. a switching frequency that grows.  The first departed segment after
#   reaching or after sliding has no previous gap and counts as twisting (the paper's
#   "twisting-like mode" after a perturbation step); a live estimate cannot know a segment's
#   final length, so the second one is provisional until it outlasts the first.


class RegimeTracker:
    """Live regime estimate, O(1) per update, no allocation (fixed preallocated rings).

    ``update(s, u)`` returns the instantaneous regime of the sample (see the definitions
    above); :attr:`regime` is the majority over the last ``window`` samples, which is what a
    20 Hz status frame should report (it does not flicker within a switching period).
    """

    __slots__ = (
        "window",
        "hold_factor",
        "s_floor",
        "_k",
        "_i",
        "_filled",
        "_ring",
        "_counts",
        "_sw_ring",
        "_sw_sum",
        "_u_sign",
        "_sign",
        "_crossings",
        "_seg_start",
        "_seg_ref",
        "_departed",
        "_last_gap",
        "_shrinking",
        "_prev_s",
        "_prev_a",
        "instant",
        "_zeros",
    )

    def __init__(
        self,
        window: int = DEFAULT_REGIME_WINDOW,
        *,
        hold_factor: float = DEFAULT_HOLD_FACTOR,
        s_floor: float = 0.0,
    ) -> None:
        if not isinstance(window, int) or window < 2:
            raise ValueError(f"window must be an integer >= 2, got {window!r}")
        if not (hold_factor >= 1.0 and math.isfinite(hold_factor)):
            raise ValueError(f"hold_factor must be finite and >= 1, got {hold_factor!r}")
        if not (s_floor >= 0.0 and math.isfinite(s_floor)):
            raise ValueError(f"s_floor must be finite and >= 0, got {s_floor!r}")
        self.window = window
        self.hold_factor = float(hold_factor)
        self.s_floor = float(s_floor)
        self._ring = bytearray(window)
        self._sw_ring = bytearray(window)
        self._zeros = bytes(window)  # reset() copies it in: a memcpy, not a Python loop
        self._counts = [0, 0, 0, 0]
        self.reset()

    def reset(self) -> None:
        """Forget the history (e.g. after a fault or a new set point)."""
        self._k = 0
        self._i = 0
        self._filled = 0
        # O(window) in C, no allocation: the controller resets on every set-point change,
        # which a streamed trajectory makes a per-cycle call.
        self._ring[:] = self._zeros
        self._sw_ring[:] = self._zeros
        self._counts[0] = self._counts[1] = self._counts[2] = self._counts[3] = 0
        self._sw_sum = 0
        self._u_sign = 0
        self._sign = 0
        self._crossings = 0
        self._seg_start = 0
        self._seg_ref = 0.0
        self._departed = False
        self._last_gap = 0
        self._shrinking = True
        self._prev_s = 0.0
        self._prev_a = math.inf
        self.instant = Regime.UNKNOWN

    @property
    def crossings(self) -> int:
        """Number of zero crossings of s seen since the last reset."""
        return self._crossings

    @property
    def switches_in_window(self) -> int:
        """Sign changes of u within the last ``window`` samples."""
        return self._sw_sum

    @property
    def regime(self) -> Regime:
        """Majority of the instantaneous regimes over the last ``window`` samples."""
        c = self._counts
        best = 0
        for r in (1, 2, 3):
            if c[r] > c[best]:
                best = r
        return Regime(best)

    def update(self, s: float, u: float) -> Regime:
        k = self._k + 1
        self._k = k
        i = self._i
        # u switching: a change between non-zero signs of u
        sw = 0
        if u > 0.0:
            if self._u_sign < 0:
                sw = 1
            self._u_sign = 1
        elif u < 0.0:
            if self._u_sign > 0:
                sw = 1
            self._u_sign = -1
        self._sw_sum += sw - self._sw_ring[i]
        self._sw_ring[i] = sw

        if s != s:  # NaN: no information, state untouched
            inst = Regime.UNKNOWN
        else:
            a = abs(s)
            sg = 1 if s > 0.0 else (-1 if s < 0.0 else 0)
            if sg != 0 and self._sign != 0 and sg != self._sign:
                if self._crossings > 0:
                    if self._departed:
                        gap = k - self._seg_start
                        last = self._last_gap
                        self._shrinking = last == 0 or gap <= last
                        self._last_gap = gap
                    else:
                        self._last_gap = 0
                        self._shrinking = True
                self._crossings += 1
                self._seg_start = k
                d = abs(s - self._prev_s)
                ref = self.hold_factor * d
                self._seg_ref = ref if ref > self.s_floor else self.s_floor
                self._departed = False
            elif self._crossings > 0 and a > self._seg_ref:
                self._departed = True
            if sg != 0:
                self._sign = sg
            if self._crossings == 0:
                inst = Regime.REACHING
            elif not self._departed:
                if self._sw_sum > 0 or a <= self.s_floor:
                    inst = Regime.SLIDING
                else:
                    inst = Regime.UNKNOWN
            elif self._last_gap == 0 or (
                self._shrinking and k - self._seg_start <= self._last_gap
            ):
                inst = Regime.TWISTING
            elif a < self._prev_a:
                inst = Regime.REACHING
            else:
                inst = Regime.UNKNOWN
            self._prev_s = s
            self._prev_a = a

        # majority ring
        if self._filled == self.window:
            self._counts[self._ring[i]] -= 1
        else:
            self._filled += 1
        self._ring[i] = inst
        self._counts[inst] += 1
        i += 1
        self._i = 0 if i == self.window else i
        self.instant = inst
        return inst


class RegimeTrackerBatch:
    """:class:`RegimeTracker`'s instantaneous classification for N trajectories at once.

    The same definitions and the same state machine (tested sample-for-sample against the
    scalar tracker), written for speed: int8/int16/bool arithmetic on preallocated buffers and
    float selects only where needed, so the batch simulator can afford it every tick.  Two
    exact reformulations: "a u switch within the last ``window`` samples" is kept as a
    saturating samples-since-last-switch counter instead of a ring sum, and the crossing step
    ``|s_k - s_(k-1)|`` is computed as ``|s_k| + |s_(k-1)|`` (equal in IEEE arithmetic, the
    signs being opposite).  ``update`` returns an int8 array of :class:`Regime` values, a
    buffer reused by the next call.
    """

    def __init__(
        self,
        n: int,
        window: int = DEFAULT_REGIME_WINDOW,
        *,
        hold_factor: float = DEFAULT_HOLD_FACTOR,
        s_floor: float = 0.0,
    ) -> None:
        RegimeTracker(window, hold_factor=hold_factor, s_floor=s_floor)  # validates
        if window > 32767:
            raise ValueError(f"window must be <= 32767 for the batch tracker, got {window}")
        self.n = n = int(n)
        self.window = window
        self.hold_factor = float(hold_factor)
        self.s_floor = float(s_floor)
        # samples since the last u switch, saturating at `window`
        self._since = np.full(n, window, dtype=np.int8 if window <= 127 else np.int16)
        self._u_last = np.zeros(n, dtype=np.int8)
        self._sign = np.zeros(n, dtype=np.int8)
        self.reached = np.zeros(n, dtype=bool)
        self._seg_len = np.zeros(n, dtype=np.int32)  # k - seg_start
        self._gap = np.zeros(n, dtype=np.int32)  # previous departed segment, 0 = none
        self._shrinking = np.ones(n, dtype=bool)  # ... and it was <= the one before it
        self._g = np.zeros(n, dtype=np.int32)
        self._seg_ref = np.zeros(n)
        self._departed = np.zeros(n, dtype=bool)
        self._a_cur = np.empty(n)
        self._a_prev = np.zeros(n)  # |s| of the previous valid sample
        self._d = np.empty(n)
        self._pos = np.empty(n, dtype=bool)
        self._neg = np.empty(n, dtype=bool)
        self._sg = np.empty(n, dtype=np.int8)
        self._us = np.empty(n, dtype=np.int8)
        self._t8 = np.empty(n, dtype=np.int8)
        self._cross = np.empty(n, dtype=bool)
        self._sw = np.empty(n, dtype=bool)
        self._b1 = np.empty(n, dtype=bool)
        self._b2 = np.empty(n, dtype=bool)
        self._zero = np.empty(n, dtype=bool)
        self._out = np.empty(n, dtype=np.int8)
        self.switched = self._sw

    @staticmethod
    def signs(x: np.ndarray, pos: np.ndarray, neg: np.ndarray, out: np.ndarray) -> np.ndarray:
        """int8 sign of ``x`` into ``out`` (0 at 0 and at NaN)."""
        np.greater(x, 0.0, out=pos)
        np.less(x, 0.0, out=neg)
        return np.subtract(pos.view(np.int8), neg.view(np.int8), out=out)

    def update(self, s: np.ndarray, u: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        sg = self.signs(s, self._pos, self._neg, self._sg)
        us = self.signs(np.asarray(u, dtype=float), self._pos, self._neg, self._us)
        return self.update_signs(s, sg, us)

    def update_signs(
        self, s: np.ndarray, sg: np.ndarray, us: np.ndarray | None = None
    ) -> np.ndarray:
        """Fast path: ``sg = sign(s)`` and ``us = sign(u)`` (int8) from the caller.

        ``us=None`` declares a pure relay ``u = -U sign(s)``: the u switches are then exactly
        the zero crossings of s.  ``self.switched`` holds this sample's u switches.
        """
        t8, cross, b1, b2, zero = self._t8, self._cross, self._b1, self._b2, self._zero
        a, pa = self._a_cur, self._a_prev
        np.abs(s, out=a)

        # zero crossings of s: a change between non-zero signs (NaN has sign 0)
        np.multiply(sg, self._sign, out=t8)
        np.less(t8, 0, out=cross)
        # u switches, and the samples since the last one (saturating at `window`)
        if us is None:
            sw = self.switched = cross
        else:
            sw = self.switched = self._sw
            np.multiply(us, self._u_last, out=t8)
            np.less(t8, 0, out=sw)
            np.equal(us, 0, out=zero)
            self._u_last *= zero.view(np.int8)
            self._u_last += us
        since = self._since
        np.less(since, self.window, out=b1)
        since += b1.view(np.int8)
        np.logical_not(sw, out=b1)
        since *= b1.view(np.int8)

        seg_len = self._seg_len
        seg_len += 1
        departed = self._departed
        if cross.any():
            # the segment that ends: its gap counts if it departed (else "no gap"), and it
            # shrank if it was not longer than the previous departed one
            shr = np.equal(self._gap, 0, out=b2)
            shr |= np.less_equal(seg_len, self._gap, out=zero)
            np.logical_not(departed, out=zero)
            shr |= zero
            shr &= cross
            np.logical_not(cross, out=b1)
            self._shrinking &= b1
            self._shrinking |= shr
            g = self._g
            np.logical_and(cross, departed, out=zero)
            np.multiply(seg_len, zero, out=g)  # seg_len where the ending segment departed
            self._gap *= b1
            self._gap += g
            d = self._d
            np.add(a, pa, out=d)  # == |s - s_prev| at a crossing
            d *= self.hold_factor
            if self.s_floor > 0.0:
                np.maximum(d, self.s_floor, out=d)
            self._seg_ref = np.where(cross, d, self._seg_ref)
            seg_len *= b1
            departed &= b1
            self.reached |= cross
            np.greater(a, self._seg_ref, out=b2)
            b2 &= b1
        else:
            np.greater(a, self._seg_ref, out=b2)
        b2 &= self.reached
        departed |= b2
        np.equal(sg, 0, out=zero)
        self._sign *= zero.view(np.int8)
        self._sign += sg

        # classification (departed implies reached):
        #   not reached                                 -> REACHING (1)
        #   held and (u switched in window or s on 0)   -> SLIDING (2), else UNKNOWN (0)
        #   departed and segment <= previous gap        -> TWISTING (3)
        #   departed, longer, |s| decreasing            -> REACHING (1), else UNKNOWN (0)
        out = self._out
        slide = np.less(since, self.window, out=b1)
        if self.s_floor > 0.0:
            slide |= np.less_equal(a, self.s_floor, out=b2)
        else:
            slide |= zero  # s == 0 exactly (NaN is overridden below)
        slide &= self.reached
        np.logical_not(departed, out=b2)
        slide &= b2
        np.logical_not(self.reached, out=b2)
        np.add(slide.view(np.int8), slide.view(np.int8), out=out)
        out += b2.view(np.int8)
        if departed.any():
            twist = np.less_equal(seg_len, self._gap, out=b1)
            twist &= self._shrinking
            twist |= np.equal(self._gap, 0, out=b2)
            twist &= departed
            np.multiply(twist.view(np.int8), 3, out=t8)
            out += t8
            np.logical_not(twist, out=b2)
            b2 &= departed  # departed and not shrinking
            if b2.any():
                b2 &= np.less(a, pa, out=b1)
                out += b2.view(np.int8)
        if zero.any():
            nan = np.isnan(s)
            if nan.any():
                out[nan] = Regime.UNKNOWN
                a[nan] = pa[nan]  # keep the last valid |s|
        self._a_cur, self._a_prev = pa, a
        return out


def regime_series(
    s: Sequence[float] | np.ndarray,
    u: Sequence[float] | np.ndarray,
    *,
    window: int = DEFAULT_REGIME_WINDOW,
    hold_factor: float = DEFAULT_HOLD_FACTOR,
    s_floor: float = 0.0,
) -> np.ndarray:
    """Instantaneous regime per sample (int8), by running a fresh :class:`RegimeTracker`."""
    tr = RegimeTracker(window, hold_factor=hold_factor, s_floor=s_floor)
    out = np.empty(len(s), dtype=np.int8)
    upd = tr.update
    sl = np.asarray(s, dtype=float).tolist()
    ul = np.asarray(u, dtype=float).tolist()
    if len(sl) != len(ul):
        raise ValueError("s and u must have the same length")
    for j in range(len(sl)):
        out[j] = upd(sl[j], ul[j])
    return out


def classify_regime(
    s: Sequence[float] | np.ndarray,
    u: Sequence[float] | np.ndarray,
    dt: float,
    *,
    window_s: float = 0.1,
    hold_factor: float = DEFAULT_HOLD_FACTOR,
    s_floor: float = 0.0,
) -> Regime:
    """Regime of an offline window of samples ``s``, ``u`` taken every ``dt`` seconds.

    The window is replayed through a :class:`RegimeTracker` whose switching window is
    ``window_s`` seconds; the result is the most frequent instantaneous regime from the first
    zero crossing of s on.  Without a crossing: REACHING if |s| ends smaller than it started
    (the surface is being approached), else UNKNOWN.
    """
    s = np.asarray(s, dtype=float)
    u = np.asarray(u, dtype=float)
    if s.shape != u.shape or s.ndim != 1:
        raise ValueError("s and u must be 1-D arrays of the same length")
    dt = _finite_positive(dt, "dt")
    window = max(2, int(round(window_s / dt)))
    reg = regime_series(s, u, window=window, hold_factor=hold_factor, s_floor=s_floor)
    after = np.flatnonzero((reg == Regime.SLIDING) | (reg == Regime.TWISTING))
    if after.size == 0:
        fin = s[np.isfinite(s)]
        if fin.size >= 2 and abs(fin[-1]) < abs(fin[0]):
            return Regime.REACHING
        return Regime.UNKNOWN
    counts = np.bincount(reg[after[0]:], minlength=4)
    return Regime(int(np.argmax(counts)))
