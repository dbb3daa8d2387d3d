"""The controller's reference ``x_ref(t)`` rebuilt from the frames on the wire.

The recorder (live, frame by frame), the trace plots and the bench report (offline, from the
MCAP) all derive ``x1 = x - x_ref(t)``, ``x2 = v - v_ref`` through :class:`ReferenceFollower`,
so they agree with each other and with the controller on which frames move the reference.
It drives one :class:`otsm_rt.reference.Reference` the way the controller drives its own (see
that module): what the controller did is visible on the wire:

* a **Setpoint** frame the controller accepts (the receive gate and ``limits.violation``, the
  controller's own checks) sets the reference at its arrival;
* a **ForceCommand** answers each Encoder frame (``answers`` = its counter): ``safe=False``
  means the controller was ACTIVE for that frame, so the ramp runs from the first such frame
  and the frame's time is the last use of the reference; the controller sends a safe command
  only when it is not ACTIVE (the answer to a frame, or at once on DISABLE, a fault or a stop),
  so any safe command halts the ramp at that last use;
* ControllerStatus frames are not needed (the commands say more, and sooner).

Bound. ``x1`` at an Encoder frame is derived when the frame arrives, before the command that
answers it, so the follower knows the controller's state up to the previous frame's answer:

* the first frame after the controller left ACTIVE *at an Encoder frame* (a limit fault on that
  frame, or a send failure) is derived with the ramp still running: off by at most ``|v|`` x the
  time since the previous frame (one period); every other way out of ACTIVE sends a safe
  command at once, and every frame after is exact;
* a new Setpoint that arrives after ENABLE but before the first Encoder frame after it: the
  controller starts the ramp at the set point's arrival, the follower at that Encoder frame, up
  to one period later -- ``x_ref`` lags by at most ``|v|`` x one period for that ramp;
* times are receive stamps, the controller's are its clock when it handles a frame: ``x_ref``
  also differs by ``|v|`` x the change of the controller's reaction latency between the frame
  that started the ramp and this one (``|v|`` x the latency jitter, microseconds).

Frames the receive gate drops (decode or sequence rejects) never reach a controller and move
nothing here. Times are receive times in integer nanoseconds, as in the trace.
"""

from __future__ import annotations

from typing import Any

from otsm_rt.reference import Reference

__all__ = ["ReferenceFollower"]

NS = 1_000_000_000


class ReferenceFollower:
    """One axis: feed it the accepted Setpoint, Encoder and ForceCommand frames in order.

    :meth:`command` also pairs each command with the Encoder frame it answers (the first
    answer of each frame; timed safe commands repeat an old ``answers`` and pair with nothing),
    which the recorder uses for the reaction latency.
    """

    def __init__(self, position: float = 0.0, velocity: float = 0.0,
                 limits: Any = None) -> None:
        self.reference = Reference(position, velocity)
        self.limits = limits  # otsm_rt.config.LimitsConfig, or None: every set point accepted
        self.refused: str | None = None  # why the last set point was refused (None: accepted)
        self._enc_ns: list[int | None] = [None] * 16  # receive time per Encoder counter
        self._open = [False] * 16  # that frame is not answered yet
        self._used_ns: int | None = None  # the last frame the controller answered ACTIVE
        self._epoch: int | None = None  # Reference times are seconds since the first frame

    @classmethod
    def from_config(cls, cfg: Any) -> ReferenceFollower:
        """From a :class:`otsm_rt.config.ControllerConfig` (initial set point, limits)."""
        return cls(cfg.setpoint.position, cfg.setpoint.velocity, cfg.limits)

    def _s(self, t_ns: int) -> float:
        if self._epoch is None:
            self._epoch = t_ns
        return (t_ns - self._epoch) / NS

    def at(self, t_ns: int) -> float:
        """``x_ref`` at receive time *t_ns* as far as the frames so far tell."""
        return self.reference.at(self._s(t_ns))

    def error(self, x: float, v: float, t_ns: int) -> tuple[float, float]:
        """``(x1, x2)`` of a state measured at *t_ns* (an Encoder frame's receive time)."""
        return self.reference.error(x, v, self._s(t_ns))

    def setpoint(self, position: float, velocity: float, t_ns: int) -> bool:
        """An accepted Setpoint frame. True if it changed the reference (a new set point);
        a set point outside the controller's limits changes nothing and sets :attr:`refused`."""
        lim = self.limits
        self.refused = lim.violation(position, velocity) if lim is not None else None
        if self.refused is not None:
            return False
        return self.reference.set(position, velocity, self._s(t_ns))

    def encoder(self, counter: int, t_ns: int) -> None:
        """An accepted Encoder frame (the controller answers it)."""
        self._enc_ns[counter] = t_ns
        self._open[counter] = True

    def pair(self, answers: int, t_ns: int, accepted: bool = True) -> tuple[int | None, str]:
        """Pair a ForceCommand received at *t_ns* with the Encoder frame it answers -- the one
        place that rule lives (the recorder and ``otsm-trace report`` use it): ``(that frame's
        receive time, "paired")`` for its first answer; ``(None, "unanswered")`` when no such
        frame came before it; ``(None, "repeated")`` when the frame was answered already (a
        timed safe command repeats an old ``answers``) or the command is one a receiver drops
        for its sequence (*accepted* False)."""
        if not accepted:
            return None, "repeated"
        t_enc = self._enc_ns[answers]
        if t_enc is None or t_enc > t_ns:
            return None, "unanswered"
        if not self._open[answers]:
            return None, "repeated"
        self._open[answers] = False
        return t_enc, "paired"

    def command(self, answers: int, safe: bool, t_ns: int, paired: bool = True) -> int | None:
        """A decoded ForceCommand received at *t_ns*. Returns the receive time of the Encoder
        frame it is the first answer to, else None (:meth:`pair`). *paired* False (a command
        the receive gate drops for its sequence): it still tells the controller's state, but
        pairs with nothing.
        """
        t_enc = self._enc_ns[answers]
        if t_enc is None or not self._open[answers] or t_enc > t_ns:
            t_enc = None
        first = self.pair(answers, t_ns, paired)[0]
        ref = self.reference
        if safe:
            if ref.running:
                ref.halt(self._s(self._used_ns if self._used_ns is not None else t_ns))
        else:
            # an active command answers the frame being handled; without that frame in the
            # trace (the recorder lost it), the command's own time is the best estimate
            used = t_ns if t_enc is None else t_enc
            self._used_ns = used
            ref.run(self._s(used))
        return first
