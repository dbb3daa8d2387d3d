"""Pure control laws for the perturbed double integrator m*x'' = u + xi, |u| <= U.

Everything here is free of I/O and side effects so that the daemon, the emulator, the offline
simulator and the tests run *the same* code.  Each law exists twice:

* ``Law.control(x1, x2) -> (u, s)``: plain floats and ``math`` only.  This is the daemon's hot
  path (one call per encoder frame), so no numpy, no allocation beyond the returned tuple.
* the array forms (``surface_array``, ``control_array``, ``surface_into``, ``sign_u_at_zero``,
  ``curve_x1``) for the batch simulator, the plots and the bench report.  They import numpy
  inside the method: importing this module (the daemon does) never loads numpy.

Conventions, shared by all laws:

* ``x1`` is the position error (measured minus reference), ``x2`` the velocity error; the
  target is the origin.  The caller shifts by the set point (the controller per frame, the
  simulator per tick).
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

The sliding-mode regime of a run (reaching, sliding, twisting) is :mod:`otsm_rt.regime`.
"""

from __future__ import annotations

import math
import numbers
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "Law",
    "OtsmLaw",
    "TsmLaw",
    "NtsmLaw",
    "BangBangLaw",
    "LAW_KINDS",
    "make_law",
]

LAW_KINDS = ("otsm", "tsm", "ntsm", "bang_bang")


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

    Subclasses provide the scalar ``control`` (hot path), ``_surface_array`` (numpy) and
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

    # vectorised (numpy imported on first use) ---------------------------------------------
    def surface_array(self, x1: Any, x2: Any) -> np.ndarray:
        import numpy as np

        return self._surface_array(np.asarray(x1, dtype=float), np.asarray(x2, dtype=float))

    def control_array(self, x1: Any, x2: Any) -> tuple[np.ndarray, np.ndarray]:
        """``u = -U sign(s)``, NaN -> 0, always in [-U, U]; on ``s == 0`` the sign
        :meth:`sign_u_at_zero` gives (0 by default)."""
        import numpy as np

        x2 = np.asarray(x2, dtype=float)
        s = self._surface_array(np.asarray(x1, dtype=float), x2)
        u = self.force_bound * ((s < 0.0).astype(float) - (s > 0.0).astype(float))
        on = s == 0.0
        if on.any():
            at_zero = self.sign_u_at_zero(np.broadcast_to(x2, s.shape)[on])
            if at_zero is not None:
                u[on] = self.force_bound * at_zero
        return u, s

    def _surface_array(self, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def surface_into(
        self, x1: np.ndarray, x2: np.ndarray, out: np.ndarray, scratch: np.ndarray
    ) -> np.ndarray:
        """``s`` into ``out`` (batch simulator); default: allocate and copy."""
        import numpy as np

        np.copyto(out, self.surface_array(x1, x2))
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
        import numpy as np

        with np.errstate(invalid="ignore", over="ignore"):
            return x1 + self._c * x2 * np.abs(x2)

    def surface_into(
        self, x1: np.ndarray, x2: np.ndarray, out: np.ndarray, scratch: np.ndarray
    ) -> np.ndarray:
        import numpy as np

        # the scalar path's operations in its order, (c*x2)*|x2| + x1: bit-identical
        with np.errstate(invalid="ignore", over="ignore"):
            np.abs(x2, out=scratch)
            np.multiply(x2, self._c, out=out)
            out *= scratch
            out += x1
        return out

    def curve_x1(self, x2: Any) -> np.ndarray:
        import numpy as np

        x2 = np.asarray(x2, dtype=float)
        return -self._c * x2 * np.abs(x2)


def _is_array(value: Any) -> bool:
    """A per-trajectory parameter (a numpy array or a list), not one number."""
    return isinstance(value, (list, tuple)) or getattr(value, "ndim", 0) != 0


class OtsmLaw(_ParabolicLaw):
    """Optimal terminal sliding mode: ``s = x1 + alpha*m/U*x2|x2|``, ``u = -U sign(s)``.

    ``alpha`` may be a numpy array (one value per trajectory) for the vectorised path only.
    """

    kind = "otsm"

    def __init__(self, alpha: Any, mass: float, force_bound: float) -> None:
        super().__init__(mass, force_bound)
        if _is_array(alpha):
            import numpy as np

            a = np.asarray(alpha, dtype=float)
            _require(bool(np.all(np.isfinite(a) & (a > 0.0))), "alpha must be finite and > 0")
            self.alpha = a  # type: ignore[assignment]
        else:
            self.alpha = _finite_positive(alpha, "alpha")
        self._c = self.alpha * self.mass / self.force_bound

    def control(self, x1: float, x2: float) -> tuple[float, float]:
        s = x1 + self._c * x2 * abs(x2)
        if s > 0.0:
            return -self.force_bound, s
        if s < 0.0:
            return self.force_bound, s
        return 0.0, s

    def describe(self) -> str:
        return f"otsm(alpha={self.alpha:g})" if isinstance(self.alpha, float) else "otsm(alpha=[...])"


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
        import numpy as np

        return -np.sign(np.nan_to_num(x2, nan=0.0))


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
        import numpy as np

        with np.errstate(invalid="ignore", over="ignore"):
            return x2 + self.beta * np.sqrt(np.abs(x1)) * np.sign(x1)

    def curve_x1(self, x2: Any) -> np.ndarray:
        import numpy as np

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
                isinstance(val, numbers.Integral) and not isinstance(val, bool),
                f"{name} must be an integer, got {val!r}",
            )
            _require(val > 0 and val % 2 == 1, f"{name} must be a positive odd integer, got {val}")
        self.p, self.q = int(p), int(q)
        self._r = self.p / self.q
        self._inv_beta = 1.0 / self.beta

    def control(self, x1: float, x2: float) -> tuple[float, float]:
        # the real odd power sign(x2)*|x2|**r, saturating to +-inf instead of OverflowError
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
        import numpy as np

        with np.errstate(invalid="ignore", over="ignore"):
            return x1 + self._inv_beta * np.sign(x2) * np.abs(x2) ** self._r

    def curve_x1(self, x2: Any) -> np.ndarray:
        import numpy as np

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
