"""The axis reference: where the axis should be, ``x_ref(t)``, and the error the law acts on.

One model, so that the controller, the simulator and the trace tools (recorder, plots, bench
report) all mean the same thing by ``x1 = x - x_ref(t)``, ``x2 = v - v_ref``. Pure, stdlib only:
the controller's hot path calls it once per encoder frame.

A set point ``(p, v)`` is followed as a ramp: while the reference *runs* (the axis is ACTIVE),
``x_ref(t) = origin + v*(t - t0)``; ``v_ref = v`` always. A constant ``x_ref = p`` with
``v_ref != 0`` would ask for ``x1 -> 0`` and ``x2 -> 0`` at once, which no trajectory meets.

* :meth:`Reference.run` (ACTIVE) starts or resumes the ramp from ``origin`` at ``now``;
* :meth:`Reference.halt` (leaving ACTIVE) stops it where it is: ``origin <- x_ref(now)``, as a
  drive halts its profile on disable, so re-enabling later resumes from there instead of
  jumping by ``v*(time away)``;
* :meth:`Reference.set` (a new set point) restarts the ramp from ``p`` at its arrival time if it
  runs, else holds ``p`` until the next :meth:`run`. A set point equal to the current one
  changes nothing: a host may stream its set point without restarting the ramp.

Times are seconds on any clock, as long as one reference always gets the same one. A time
before the start of the current run counts as the start: a ramp never runs backwards.

How the controller (:class:`otsm_rt.controller.ControllerCore`) drives it, in frames, so that
every reference value it used can be rebuilt from the wire (``otsm_tools.trace.reference``):
the ramp runs from the first frame handled in ACTIVE -- the first Encoder frame, or a new
Setpoint arriving in ACTIVE before that -- and halts where the last Encoder frame handled in
ACTIVE used it. The instant of ENABLE/DISABLE between two frames is invisible to the law (it
only reads ``x_ref`` at Encoder frames) and differs from these by less than one period.
The simulator's axis is ACTIVE from ``t = 0``: ``x_ref(t) = p + v*t``.
"""

from __future__ import annotations

__all__ = ["Reference"]


class Reference:
    """The set point ``(position, velocity)`` followed as a ramp that runs only while ACTIVE.

    ``position``/``velocity``: the set point as commanded; ``origin``: where the ramp starts
    (``position``, or where it was halted); ``t0``: when the current run started; ``running``.
    """

    __slots__ = ("position", "velocity", "origin", "t0", "running")

    def __init__(self, position: float = 0.0, velocity: float = 0.0) -> None:
        self.position = float(position)
        self.velocity = float(velocity)
        self.origin = self.position
        self.t0 = 0.0
        self.running = False

    def set(self, position: float, velocity: float, now: float) -> bool:
        """A set point arrived at *now*. True if it is new (the ramp restarts from it)."""
        position = float(position)
        velocity = float(velocity)
        if position == self.position and velocity == self.velocity:
            return False
        self.position = position
        self.velocity = velocity
        self.origin = position
        self.t0 = now  # a held reference gets its t0 from run()
        return True

    def run(self, now: float) -> None:
        """Start (or resume) the ramp from ``origin`` at *now*; no-op if it runs already."""
        if not self.running:
            self.running = True
            self.t0 = now

    def halt(self, now: float) -> None:
        """Stop the ramp where it is at *now* (``origin <- at(now)``); no-op if it is held."""
        if self.running:
            self.origin = self.at(now)
            self.running = False

    def at(self, now: float) -> float:
        """``x_ref(now)``."""
        if self.running:
            dt = now - self.t0
            if dt > 0.0:
                return self.origin + self.velocity * dt
        return self.origin

    def error(self, x: float, v: float, now: float) -> tuple[float, float]:
        """``(x1, x2) = (x - x_ref(now), v - v_ref)``: the state the law acts on."""
        return x - self.at(now), v - self.velocity

    def __repr__(self) -> str:
        state = f"running since {self.t0:g}" if self.running else "held"
        return (f"Reference(position={self.position:g}, velocity={self.velocity:g}, "
                f"origin={self.origin:g}, {state})")
