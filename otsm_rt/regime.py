"""Sliding-mode regime classification from the sliding variable ``s`` and the command ``u``.

:class:`RegimeTracker` is the daemon's live estimate: plain Python, O(1) per sample, fixed
preallocated rings, no numpy (the controller imports this module).  The offline and batch forms
-- :class:`RegimeTrackerBatch` (the batch simulator, N trajectories per tick),
:func:`regime_series` and :func:`classify_regime` -- work on numpy arrays and import numpy
when first used, so importing this module never loads it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import IntEnum
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "Regime",
    "RegimeTracker",
    "RegimeTrackerBatch",
    "classify_regime",
    "regime_series",
    "DEFAULT_REGIME_WINDOW",
    "DEFAULT_HOLD_FACTOR",
    "SWITCH_WINDOW_FRACTION",
    "default_switch_window",
]


class Regime(IntEnum):
    """The regimes, with the values the ``ControllerStatus.Regime`` signal carries."""

    UNKNOWN = 0
    REACHING = 1
    SLIDING = 2
    TWISTING = 3
    TIME_OPTIMAL = 4


DEFAULT_REGIME_WINDOW = 100
"""Samples (0.1 s at 1 kHz) of the live estimate's majority vote."""

SWITCH_WINDOW_FRACTION = 4
"""A sliding mode must show a ``u`` switch within ``window // 4`` samples (25 ms at the
default, 50 ms at the controller's 0.2 s): slower than that, a held segment rides the curve."""


def default_switch_window(window: int) -> int:
    """``window // 4`` (at least 1): the switch window of a tracker with this majority window."""
    return max(1, window // SWITCH_WINDOW_FRACTION)

DEFAULT_HOLD_FACTOR = 1.25
"""How far |s| may grow past its value at the crossing, in crossing steps plus one, and
still count as "held near 0" (1.25: a quarter of the step; see the definitions below)."""

# Definitions (one "segment" = the samples from one zero crossing of s to the next).
#
# * A *crossing* is a change between non-zero signs of s (zeros are skipped, NaN ignored).
#   The crossing step d = |s_k - s_(k-1)| is the one-tick motion of s across the surface,
#   bounded by |s'|*dt; it is the natural, unit-free scale of "near 0" for a sampled loop.
# * A segment is *held* while |s| <= max(|s_c| + (hold_factor - 1)*d, s_floor), s_c the first
#   sample after the crossing.  In a discrete sliding mode the surface attracts from both
#   sides (s*s' < 0), so after the crossing |s| only moves back towards 0: the peak is |s_c|
#   (measured: exactly so in every sliding phase of the shipped scenarios).  A trajectory that
#   leaves the surface after crossing grows |s| beyond it: by orders of magnitude in a twist
#   or after a perturbation kick, and by a fraction of d in the limit cycle a twisting law
#   settles into at the sampling limit.  That fraction is what hold_factor = 1.25 separates
#   (the growth past |s_c| in the steady state, unperturbed m = 0.1, U = 1, 1 kHz, in units
#   of d, which for an unperturbed plant depends on alpha and the integrator only): Euler
#   alpha = 0.3 -> 1.02, 0.5 -> 0.40, 0.6 -> 0.21, >= 0.8 -> 0; ZOH alpha = 0.3 -> 0.33
#   (friction 0.29), 0.45 -> 0.10, >= 0.6 -> 0.  So the steady state of alpha = 0.3 is
#   twisting and that of alpha = 0.6 sliding on both integrators.  s_floor is an absolute
#   floor (e.g. the encoder resolution mapped to s) below which s is on the surface whatever
#   the crossing step was.
# * REACHING:  no crossing yet; or, after a departure, s is one-signed, |s| is decreasing and
#   the segment is already longer than the previous one (not a shrinking twist).
# * SLIDING:   the segment is held and u switched within the last `switch_window` samples
#   (default window // 4), i.e. the switching runs at a rate >= 1/switch_window (at
#   alpha = 0.6 a sliding OTSM switches every ~6 ticks, at alpha = 1 every ~2).
# * TIME_OPTIMAL: the segment is held, u is non-zero and did not switch within the switch
#   window:
#   the trajectory rides the switching curve at full force without chattering -- the
#   time-optimal (Fuller) deceleration of alpha = 0.5 and of the bang-bang law, and its
#   perturbed twin (alpha * (1 - xi*sign(x2)/U) = 0.5, e.g. alpha = 1 while xi = U/2 pushes
#   along the velocity).  Tolerance: |s| stays within the hold band of the crossing with no
#   switch for a whole switch window.  Measured from (-1, 0), unperturbed, m = 0.1, U = 1,
#   1 kHz, Euler and ZOH: alpha in [0.5, 0.52] (0.4975 overshoots: twisting; 0.525 corrects
#   often enough: sliding; the settling time at 0.52 is 2 % above that at 0.5).  The ride
#   must outlast the switch window plus half the majority window (0.15 s for the controller's
#   0.2 s); from (-0.1, 0) it lasts 0.1 s.  Held with u = 0 (a safe command) is UNKNOWN.
# * TWISTING:  the segment departed, the previous departed segment was not longer than the
#   one before it, and this one is (so far) not longer than the previous: crossings with
#   shrinking (or equal, a limit cycle) gaps.  The first departed segment after reaching or
#   after sliding has no previous gap and counts as twisting (the paper's "twisting-like
#   mode" after a perturbation step); a live estimate cannot know a segment's final length,
#   so the second one is provisional until it outlasts the first.  A held segment that
#   follows a departed one is twisting too while it is not longer than that one: it has not
#   shown yet that it stays on the surface (in a twisting limit cycle every segment departs,
#   a few samples after its crossing).


class RegimeTracker:
    """Live regime estimate, O(1) per update, no allocation (fixed preallocated rings).

    ``update(s, u)`` returns the instantaneous regime of the sample (see the definitions
    above); :attr:`regime` is the majority over the last ``window`` samples, which is what a
    20 Hz status frame should report (it does not flicker within a switching period).
    """

    __slots__ = (
        "window",
        "switch_window",
        "hold_factor",
        "_growth",
        "s_floor",
        "_k",
        "_i",
        "_filled",
        "_ring",
        "_counts",
        "_sw_ring",
        "_sw_sum",
        "_since_sw",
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
        switch_window: int | None = None,
    ) -> None:
        if not isinstance(window, int) or window < 2:
            raise ValueError(f"window must be an integer >= 2, got {window!r}")
        switch_window = default_switch_window(window) if switch_window is None else switch_window
        if not isinstance(switch_window, int) or not 1 <= switch_window <= window:
            raise ValueError(f"switch_window must be an integer in [1, window], got "
                             f"{switch_window!r}")
        if not (hold_factor >= 1.0 and math.isfinite(hold_factor)):
            raise ValueError(f"hold_factor must be finite and >= 1, got {hold_factor!r}")
        if not (s_floor >= 0.0 and math.isfinite(s_floor)):
            raise ValueError(f"s_floor must be finite and >= 0, got {s_floor!r}")
        self.window = window
        self.switch_window = switch_window
        self.hold_factor = float(hold_factor)
        self._growth = self.hold_factor - 1.0
        self.s_floor = float(s_floor)
        self._ring = bytearray(window)
        self._sw_ring = bytearray(window)
        self._zeros = bytes(window)  # reset() copies it in: a memcpy, not a Python loop
        self._counts = [0, 0, 0, 0, 0]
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
        self._counts[4] = 0
        self._sw_sum = 0
        self._since_sw = self.switch_window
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
        for r in (1, 2, 3, 4):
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
        if sw:
            self._since_sw = 0
        elif self._since_sw < self.switch_window:
            self._since_sw += 1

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
                ref = a + self._growth * abs(s - self._prev_s)
                self._seg_ref = ref if ref > self.s_floor else self.s_floor
                self._departed = False
            elif self._crossings > 0 and a > self._seg_ref:
                self._departed = True
            if sg != 0:
                self._sign = sg
            if self._crossings == 0:
                inst = Regime.REACHING
            elif not self._departed:
                if self._last_gap > 0 and self._shrinking and (
                    k - self._seg_start <= self._last_gap
                ):
                    inst = Regime.TWISTING
                elif self._since_sw < self.switch_window or a <= self.s_floor:
                    inst = Regime.SLIDING
                elif u > 0.0 or u < 0.0:
                    inst = Regime.TIME_OPTIMAL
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
    exact reformulations: "a u switch within the last ``switch_window`` samples" is a
    saturating samples-since-last-switch counter (as in the scalar tracker), and the crossing step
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
        switch_window: int | None = None,
    ) -> None:
        import numpy as np

        sw_win = RegimeTracker(window, hold_factor=hold_factor, s_floor=s_floor,
                               switch_window=switch_window).switch_window  # validates
        if window > 32767:
            raise ValueError(f"window must be <= 32767 for the batch tracker, got {window}")
        self.n = n = int(n)
        self.window = window
        self.switch_window = sw_win
        self.hold_factor = float(hold_factor)
        self.s_floor = float(s_floor)
        # samples since the last u switch, saturating at `switch_window`
        self._since = np.full(n, sw_win, dtype=np.int8 if sw_win <= 127 else np.int16)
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
        self._b3 = np.empty(n, dtype=bool)
        self._b4 = np.empty(n, dtype=bool)
        self._zero = np.empty(n, dtype=bool)
        self._out = np.empty(n, dtype=np.int8)
        self.switched = self._sw

    @staticmethod
    def signs(x: np.ndarray, pos: np.ndarray, neg: np.ndarray, out: np.ndarray) -> np.ndarray:
        """int8 sign of ``x`` into ``out`` (0 at 0 and at NaN)."""
        import numpy as np

        np.greater(x, 0.0, out=pos)
        np.less(x, 0.0, out=neg)
        return np.subtract(pos.view(np.int8), neg.view(np.int8), out=out)

    def update(self, s: np.ndarray, u: np.ndarray) -> np.ndarray:
        import numpy as np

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
        import numpy as np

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
        np.less(since, self.switch_window, out=b1)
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
            d *= self.hold_factor - 1.0
            d += a  # the hold band |s_c| + (hold_factor - 1)*d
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

        # classification (departed implies reached; "held" = reached and not departed):
        #   not reached                                          -> REACHING (1)
        #   held, after a departed segment, not longer than it   -> TWISTING (3, provisional)
        #   else held and (u switched in switch window or s on 0) -> SLIDING (2)
        #   else held and u != 0                                 -> TIME_OPTIMAL (4)
        #   departed and segment <= previous gap                 -> TWISTING (3)
        #   departed, longer, |s| decreasing                     -> REACHING (1), else UNKNOWN
        b3, b4 = self._b3, self._b4
        out = self._out
        held = np.logical_not(departed, out=b1)
        held &= self.reached
        slide = np.less(since, self.switch_window, out=b3)
        if self.s_floor > 0.0:
            slide |= np.less_equal(a, self.s_floor, out=b4)
        else:
            slide |= zero  # s == 0 exactly (NaN is overridden below)
        slide &= held
        prov = None
        if self._gap.any():  # only after a departed segment
            prov = np.greater(self._gap, 0, out=b2)
            prov &= self._shrinking
            prov &= np.less_equal(seg_len, self._gap, out=b4)
            prov &= held
            if prov.any():
                np.logical_not(prov, out=b4)
                slide &= b4
                held &= b4  # neither sliding nor time-optimal
                np.multiply(prov.view(np.int8), 3, out=t8)
            else:
                prov = None
        np.add(slide.view(np.int8), slide.view(np.int8), out=out)
        if prov is not None:
            out += t8
        np.logical_not(self.reached, out=b4)
        out += b4.view(np.int8)
        # held, neither sliding nor provisional twisting, u != 0: time-optimal
        held &= np.logical_not(slide, out=b4)
        if us is not None:
            held &= np.not_equal(us, 0, out=b4)
        if held.any():
            np.multiply(held.view(np.int8), 4, out=t8)
            out += t8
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
    import numpy as np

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
    import numpy as np

    s = np.asarray(s, dtype=float)
    u = np.asarray(u, dtype=float)
    if s.shape != u.shape or s.ndim != 1:
        raise ValueError("s and u must be 1-D arrays of the same length")
    try:
        dt = float(dt)
    except (TypeError, ValueError):
        raise ValueError(f"dt must be a number, got {dt!r}") from None
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be finite and > 0, got {dt!r}")
    window = max(2, int(round(window_s / dt)))
    reg = regime_series(s, u, window=window, hold_factor=hold_factor, s_floor=s_floor)
    after = np.flatnonzero(reg >= Regime.SLIDING)  # SLIDING, TWISTING or TIME_OPTIMAL
    if after.size == 0:
        fin = s[np.isfinite(s)]
        if fin.size >= 2 and abs(fin[-1]) < abs(fin[0]):
            return Regime.REACHING
        return Regime.UNKNOWN
    counts = np.bincount(reg[after[0]:], minlength=len(Regime))
    return Regime(int(np.argmax(counts)))
