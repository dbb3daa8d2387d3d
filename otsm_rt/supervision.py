"""E2E link supervision: the AUTOSAR E2E profile-2 state machine over a window, per stream.

Why: the receive gate (:mod:`otsm_rt.validate`) judges one frame; it cannot tell a link that
loses a frame now and then from one that is dying, nor a frame that merely did not come from a
stream that delivers garbage. Like AUTOSAR's E2E state machine (E2E_SMCheck), each received
stream keeps the outcome of its last ``window`` frames and derives a state from the counts:

    outcome   what it means                                   pushed by the controller
    OK        a valid new frame                               per accepted frame
    ERROR     bad data: CRC, repeated counter, DLC, range...  per rejected frame of the stream
    NODATA    no new data: a frame that never came            per lost counter, and
              (counter gap) or was discarded for its          max_delta + 1 per WRONG_SEQUENCE
              sequence after a long gap                       (at least that many were lost)

    INIT      no OK frame in the window yet
    VALID     errors < max_error and nodata < max_nodata (and an OK frame in the window)
    INVALID   errors >= max_error           (entered from any state)
    NODATA    nodata >= max_nodata          (entered from any state; INVALID wins)

Leaving INVALID or NODATA needs the counts back at half their thresholds or below (hysteresis:
a link at the edge does not flap). The state recovers by itself; what the *axis* does about it
(a latched fault, CLEAR_FAULT refused while the state is not VALID) is the controller's policy.
``max_nodata = 0`` (or more than the window) turns the NODATA judgement off (event streams such as Setpoint/Control, which
have no expected rate). Pure and O(1) per outcome: a ring of bytes and two counts.
"""

from __future__ import annotations

from otsm_rt.codec import LinkState

__all__ = ["ERROR", "NODATA", "OK", "LinkSupervisor"]

OK = 0
ERROR = 1
NODATA = 2
_EMPTY = 3

_INIT, _VALID, _NODATA, _INVALID = (LinkState.INIT, LinkState.VALID, LinkState.NODATA,
                                    LinkState.INVALID)


class LinkSupervisor:
    """Outcome window of one stream and its :class:`~otsm_rt.codec.LinkState`."""

    __slots__ = ("window", "max_error", "max_nodata", "_ring", "_i", "counts", "state")

    def __init__(self, window: int, max_error: int, max_nodata: int = 0) -> None:
        if window < 1 or not 1 <= max_error <= window or max_nodata < 0:
            raise ValueError(f"need 1 <= max_error <= window and max_nodata >= 0, "
                             f"got window={window} max_error={max_error} "
                             f"max_nodata={max_nodata}")
        self.window = window
        self.max_error = max_error
        self.max_nodata = max_nodata
        self._ring = bytearray([_EMPTY]) * window
        self._i = 0
        self.counts = [0, 0, 0, window]  # OK, ERROR, NODATA, empty slots
        self.state = _INIT

    @property
    def errors(self) -> int:
        return self.counts[ERROR]

    @property
    def nodata(self) -> int:
        return self.counts[NODATA]

    def push(self, outcome: int, n: int = 1) -> LinkState:
        """Record *n* outcomes (OK, ERROR or NODATA); returns the new state."""
        ring, counts, w = self._ring, self.counts, self.window
        i = self._i
        for _ in range(n if n < w else w):
            counts[ring[i]] -= 1
            ring[i] = outcome
            counts[outcome] += 1
            i += 1
            if i == w:
                i = 0
        self._i = i
        return self._judge()

    def _judge(self) -> LinkState:
        c = self.counts
        err, nod = c[ERROR], c[NODATA]
        mx_e, mx_n = self.max_error, self.max_nodata
        if err >= mx_e:
            self.state = _INVALID
        elif mx_n and nod >= mx_n:
            self.state = _NODATA
        elif self.state is _INVALID or self.state is _NODATA:
            if err <= mx_e // 2 and (not mx_n or nod <= mx_n // 2) and c[OK]:
                self.state = _VALID
        elif c[OK]:
            self.state = _VALID
        return self.state

    def reset(self) -> None:
        """Forget the window (a cleared fault starts a fresh judgement)."""
        self._ring[:] = bytearray([_EMPTY]) * self.window
        self._i = 0
        self.counts[:] = [0, 0, 0, self.window]
        self.state = _INIT
