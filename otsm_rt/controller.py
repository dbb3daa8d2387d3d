"""The controller: encoder frames in, bounded force commands out, with watchdogs and a safe state.

Two halves, moteus/python-can style:

* :class:`ControllerCore` -- the whole state machine, **I/O-free**. ``on_frames(batch, now)``
  (``on_message(msg, now)`` for one frame) and ``on_timer(now)`` return the frames to send;
  ``next_deadline()`` says when the timer is due. Time is injected (monotonic seconds), so tests
  drive it deterministically frame by frame.
* :func:`run` -- the real-time loop, the only place with I/O: block in ``bus.recv`` until the next
  deadline, drain what is queued, feed the core, hand what it returns to the socket at once, ping
  the systemd watchdog from the loop itself (a stalled loop stops the pings), survive bus errors.

Time-aware safety (issue 12). Every frame is judged by its *arrival* time -- the kernel's receive
timestamp put on the loop's monotonic clock -- not by when the loop took it out of the socket:

* **freshness**: the feedback watchdog runs on the arrival of the newest valid Encoder frame; a
  command is never computed from a frame older than ``watchdog.max_feedback_age_periods`` (such
  a frame is counted ``stale`` and not answered; ``stale_max`` in a row are FEEDBACK_STALE);
* **drain to newest**: one wake-up takes everything queued; Control/Setpoint frames apply in
  order, only the newest valid Encoder frame is answered, the older ones count as ``superseded``
  (each is still validated, supervised and limit-checked). A stalled loop resumes with one fresh
  answer, not a burst of stale ones;
* **link supervision** (:mod:`otsm_rt.supervision`): the Encoder stream and the host stream each
  have an AUTOSAR-E2E-style window; INVALID (too much bad data) is REJECT_RATE, NODATA (too
  many frames missing) is FEEDBACK_TIMEOUT;
* **self-monitoring**: a loop that was away longer than the feedback timeout (the oldest frame of
  a batch, or a timed wake-up, that late) counts an ``overrun``;
* the drive reports (DriveStatus.STALE_COMMANDS) when it refused our commands as answering too
  old a sample -- the round trip only the drive can time; ``stale_max`` such frames in a row while
  ACTIVE are FEEDBACK_STALE too.

The clock: python-can's SocketCAN ``msg.timestamp`` is SO_TIMESTAMP, wall clock (the
``time.time()`` domain; the virtual bus stamps ``time.time()`` at send too), while the loop runs on
``time.monotonic()``. :func:`run` samples ``offset = wall() - clock()`` once per wake-up and sets
:attr:`ControllerCore.clock_offset`; ``arrival = msg.timestamp - offset``. A frame without a
timestamp (0.0) arrives "now"; an arrival after ``now`` (a wall-clock step backwards between the
stamp and the sample) is taken as ``now``; a step forwards makes frames look older (stale: the
safe side). A receiver that reads SO_TIMESTAMPNS itself feeds ``on_frames`` with
``(arrival, msg)`` pairs on the loop's clock directly.

Two receive paths, one set of decisions: ``on_frames`` is built on the batch protocol
(``begin_batch``, ``take``/``take_encoder``/``take_host`` per frame, ``finish_batch``), which
works on plain values; on SocketCAN :func:`run` feeds it from the raw socket without any
``can.Message`` (:mod:`otsm_rt.lean`), on every other backend from python-can's messages.

The ``otsm-controller`` process around them (command line, configuration, real time, signals)
is :mod:`otsm_rt.cli`.

Lifecycle (CiA 402 / ros2_control style)::

    INIT --valid Encoder--> READY --ENABLE (or --auto-enable)--> ACTIVE
    READY/ACTIVE --fault--> FAULT --CLEAR_FAULT--> READY (INIT while feedback is stale)
    ACTIVE --DISABLE--> READY;  any --STOP / SIGTERM--> safe command, STOPPED, exit 0

Outside ACTIVE every command has the safe flag and u = 0 -- or, with ``watchdog.safe_state:
brake`` after a stop whose feedback is still valid (DISABLE, LIMIT, BUS_ERROR, REJECT_RATE of
the host stream), u = -U sign(v) until standstill (|v| <= U/m * period, one period of full
deceleration), then 0. Feedback loss or doubt (FEEDBACK_TIMEOUT, FEEDBACK_STALE, REJECT_RATE of
the Encoder stream, BUS_OFF, INTERNAL) is always u = 0. In ACTIVE u is the law's output on the
set-point-shifted state, clamped to [-U, U], never NaN. A rejected frame is counted and never
changes the output (no command answers it).
"""

from __future__ import annotations

import math
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any

import can

from otsm_rt import codec, laws, validate
from otsm_rt import log as olog
from otsm_rt import supervision as sv
from otsm_rt.bus import ERROR_REASONS, describe, error_reasons, send_final
from otsm_rt.codec import ControlCmd, DriveStatus, Fault, LinkState, MsgType, Reject, State, Target
from otsm_rt.config import ControllerConfig
from otsm_rt.lean import LeanPort, lean_capable
from otsm_rt.reference import Reference
from otsm_rt.regime import RegimeTracker
from otsm_rt.stats import Ring, count_ids

__all__ = [
    "ControllerCore",
    "LoopHooks",
    "fault_names",
    "run",
]

LATENCY_RING = 1 << 16          # ~65 s of 1 kHz samples (512 KiB, allocated once)
REGIME_WINDOW_S = 0.2           # RegimeTracker window (samples = this / period)
MAX_RECV_TIMEOUT_S = 0.1        # upper bound on one bus.recv: stop/signal latency
REOPEN_BACKOFF_S = (0.1, 0.2, 0.5, 1.0, 2.0)
MAX_DRAIN = 512                 # frames taken per wake-up at most (a babbler cannot stall it)
EVENT_LOG_INTERVAL_S = 1.0      # overrun / bus-error / stale log lines: at most one a second
SEND_FAILURES_BEFORE_REOPEN = 200   # consecutive failed sends that mean "the backend is gone"
SETPOINT_LOG_INTERVAL_S = 1.0  # also the drive-status log interval

_log = olog.get_logger("otsm.controller")

# Hot-path constants: module globals are cheaper to reach than enum class attributes.
_INIT, _READY, _ACTIVE, _FAULT, _STOPPED = (State.INIT, State.READY, State.ACTIVE, State.FAULT,
                                            State.STOPPED)
_F_LIMIT = Fault.LIMIT
_STALE_BIT = int(DriveStatus.STALE_COMMANDS)
#: Faults after which the feedback is still trusted: safe_state brake may stop the axis.
_BRAKE_FAULTS = int(Fault.LIMIT | Fault.BUS_ERROR)
_force_word = codec.force_word
_seal = codec.seal
_encoder_fields = codec.encoder_fields


def fault_names(faults: int) -> str:
    """``FEEDBACK_TIMEOUT|LIMIT`` (``none`` for 0): the cause spelled out for logs and STATUS=."""
    if not faults:
        return "none"
    return "|".join(f.name for f in Fault if f.value & faults and f.name)


class ControllerCore:
    """The controller's state machine: frames and time in, frames out. No I/O, no sleeping.

    ``now`` is monotonic seconds (any origin; tests use 0.0). ``msg.timestamp`` minus
    :attr:`clock_offset` is a frame's arrival on that clock (see the module docstring): tests
    script kernel timestamps by setting ``msg.timestamp`` with the offset left at 0.
    """

    def __init__(self, cfg: ControllerConfig, *, auto_enable: bool = False,
                 log: Any = None, now: float = 0.0,
                 latency_capacity: int = LATENCY_RING) -> None:
        self.cfg = cfg
        self.log = log if log is not None else _log
        self.node_id = node = cfg.node_id
        self.auto_enable = auto_enable
        self.U = float(cfg.force_bound)
        self.period = float(cfg.period_s)
        self.timeout = float(cfg.watchdog.feedback_timeout_periods) * self.period
        self.max_age = float(cfg.max_feedback_age_s)
        self.stale_max = cfg.watchdog.stale_max
        self.brake = cfg.watchdog.safe_state == "brake"
        self._v_stop = self.U / float(cfg.mass) * self.period  # one period of full braking
        self.clock_offset = 0.0         # wall - loop clock, set by run() per wake-up
        self.status_period = 1.0 / float(cfg.watchdog.status_rate_hz)
        self._law = laws.make_law(cfg.law, cfg.mass, cfg.force_bound)
        self._control = self._law.control
        self.regime = RegimeTracker(max(2, int(round(REGIME_WINDOW_S / self.period))))
        self.validator = validate.RxValidator(
            node, (MsgType.ENCODER, MsgType.SETPOINT, MsgType.CONTROL))
        self._enc_id = codec.frame_id(node, MsgType.ENCODER)
        self._sp_id = codec.frame_id(node, MsgType.SETPOINT)
        self._ctl_id = codec.frame_id(node, MsgType.CONTROL)
        self._cmd_id = codec.frame_id(node, MsgType.FORCE_COMMAND)
        self._ids = frozenset((self._enc_id, self._sp_id, self._ctl_id))
        self.limits = cfg.limits
        self._violation = cfg.limits.violation
        # x_ref(t) runs from the first frame handled in ACTIVE (encoder or new set point) and
        # halts where the last encoder frame in ACTIVE used it (see otsm_rt.reference).
        self.reference = Reference(cfg.setpoint.position, cfg.setpoint.velocity)
        self._ref_used_at = now  # the last encoder frame that used the reference
        # lifecycle
        self.state = State.INIT
        self.faults = 0
        self.revision = 0               # bumps on every state/fault change (STATUS= updates)
        self.stop_requested = False
        self.stop_reason: str | None = None
        # feedback watchdog
        self._fb_last: float | None = None
        self._fb_lost = False
        self._next_safe = math.inf
        self.last_answered = 0          # alive counter of the last valid encoder frame
        self.last_position = math.nan
        self.last_velocity = math.nan
        self.last_force = 0.0
        self.last_s = math.nan
        self.drive_status = 0           # Encoder.status nibble (0 = drive OK), logged on change
        # E2E link supervision: the Encoder stream (judged for missing data too) and the host
        # stream (Setpoint/Control: events, so bad data only)
        wdc = cfg.watchdog
        self.feedback_link = sv.LinkSupervisor(wdc.reject_window, wdc.reject_max, wdc.lost_max)
        self.host_link = sv.LinkSupervisor(wdc.reject_window, wdc.reject_max, 0)
        self._wrong_seq_lost = self.validator.max_delta + 1
        # freshness and self-monitoring
        self.stale = 0                  # newest Encoder frames too old to act on
        self.stale_by_drive = 0         # Encoder frames whose drive refused a stale command
        self._stale_run = 0
        self._drive_stale_run = 0
        self.superseded = 0             # valid Encoder frames a newer queued one replaced
        # Answers that left older than max_feedback_age: the loop stalled after its freshness
        # check, before the send (no check can close that window; the drive's own
        # stale_command_periods refuses them on arrival). Measured on the send's clock read.
        self.late_answers = 0
        self.overruns = 0
        self.overrun_max_ms = 0.0
        self.batches = 0
        self.bus_errors = dict.fromkeys(ERROR_REASONS, 0)
        self._braking = False
        self._safe_due = False          # a fault/stop in this batch wants a safe command
        self._log_at: dict[str, float] = {}
        self._log_skipped: dict[str, int] = {}
        # tx
        self._cmd_ctr = codec.AliveCounter()
        self._status_ctr = codec.AliveCounter()
        self._rejects_ctr = codec.AliveCounter()
        self._health_ctr = codec.AliveCounter()
        self._reasons = tuple(Reject)
        self._reason_i = 0
        self._next_status = now
        self._answer: can.Message | None = None
        self._answer_rx = 0.0
        # bus health
        self.bus_failing = False        # sends/receives failing right now
        self.controller_bus_off = False  # CAN controller reported bus-off, no restart seen yet
        self.consecutive_send_failures = 0
        # statistics
        self.latency_us = Ring(latency_capacity)
        self.last_latency_us = 0.0
        self.cycles = 0                 # encoder frames answered
        self.commands = 0               # ForceCommand frames emitted (answers + timed safe)
        self.safe_commands = 0
        self.status_frames = 0
        self.error_frames = 0
        self.foreign_frames = 0
        self.send_failures = 0
        self.sent_by_id: dict[int, int] = {}  # frames the socket took, by id (stats line)
        self.reopens = 0
        self.setpoint_rejected = 0
        self.latency_discarded = 0
        self.internal_errors = 0
        self._sp_log_at = -math.inf
        self._sp_log_skipped = 0
        self._ds_log_at = -math.inf
        self._ds_log_skipped = 0

    # ------------------------------------------------------------------ public API
    def start(self, now: float) -> None:
        """Rebase the timers to the loop's clock (first status frame due at once)."""
        self._next_status = now
        if self._fb_last is not None:
            self._fb_last = now

    @property
    def healthy(self) -> bool:
        """False after an internal error: the loop then stops the systemd watchdog pings."""
        return not (self.faults & Fault.INTERNAL)

    @property
    def safe(self) -> bool:
        return self.state != State.ACTIVE

    def next_deadline(self) -> float:
        """When :meth:`on_timer` must run next (monotonic seconds)."""
        d = self._next_status
        if self._fb_lost:
            if self.state == State.FAULT and self._next_safe < d:
                d = self._next_safe
        elif self._fb_last is not None and self.state != State.INIT:
            t = self._fb_last + self.timeout
            if t < d:
                d = t
        return d

    def arrival(self, msg: can.Message, now: float) -> float:
        """*msg*'s arrival on the loop's clock: its receive timestamp less :attr:`clock_offset`;
        ``now`` for a frame without one (0.0) or one stamped after ``now``."""
        ts = msg.timestamp
        if not ts:
            return now
        a = ts - self.clock_offset
        return a if a < now else now

    def on_message(self, msg: can.Message, now: float) -> list[can.Message]:
        """One received frame -> frames to send now (usually one ForceCommand or nothing)."""
        return self.on_frames(((self.arrival(msg, now), msg),), now)

    def on_frames(self, batch: Sequence[tuple[float, can.Message]],
                  now: float) -> list[can.Message]:
        """Everything one wake-up drained, as ``(arrival, msg)`` in receive order.

        Error, Control and Setpoint frames take effect in order; every Encoder frame is
        validated, supervised and checked against the limits, but only the newest valid one is
        answered -- and only if it is fresh (at most ``max_feedback_age`` old at *now*). At most
        one ForceCommand per batch: that answer, or the safe command a fault in the batch asks
        for.
        """
        self.begin_batch()
        take = self.take
        for arrival, msg in batch:
            take(arrival, msg, now)
        w = self.finish_batch(now)
        out = self._b_out
        if w >= 0:
            self._answer = m = codec.message(self._cmd_id, w)
            out.append(m)
        return out

    # The batch protocol, shared by on_frames and the lean SocketCAN path (otsm_rt.lean):
    # begin_batch(); take()/take_encoder() per frame in receive order; finish_batch().
    def begin_batch(self) -> None:
        """Start one wake-up's batch."""
        self.batches += 1
        self._b_out: list[can.Message] = []
        self._b_first = math.inf
        self._b_newest = False

    def take(self, arrival: float, msg: can.Message, now: float) -> None:
        """One frame of the batch as a python-can message (every kind of frame)."""
        if arrival < self._b_first:
            self._b_first = arrival
        if msg.is_error_frame:
            self._on_error_frame(msg, now)
            return
        aid = msg.arbitration_id
        if aid not in self._ids:
            # Not ours (a backend without filtering, or a shared bus): ignore, not a reject.
            self.foreign_frames += 1
            return
        v = self.validator
        lost0 = v.lost_frames
        frame = v.check(msg)
        if aid == self._enc_id:
            if frame is None:
                self._on_feedback_rejected(now)
                return
            self._encoder(frame.position, frame.velocity, frame.status, frame.counter,
                          v.lost_frames - lost0, msg.timestamp, arrival, now)
            return
        self._host_frame(aid, frame, arrival)

    def take_encoder(self, arrival: float, data: Any, stamp: float, now: float) -> None:
        """One Encoder frame of this node (classic, standard id, 8 bytes) from its bytes:
        :meth:`take` without a message object. *stamp*: its receive time, wall clock."""
        if arrival < self._b_first:
            self._b_first = arrival
        v = self.validator
        lost0 = v.lost_frames
        w = v.check_word(self._enc_id, data)
        if w < 0:
            self._on_feedback_rejected(now)
            return
        x, vel, status, counter = _encoder_fields(w)
        self._encoder(x, vel, status, counter, v.lost_frames - lost0, stamp, arrival, now)

    def take_host(self, arrival: float, aid: int, data: Any, now: float) -> None:
        """One Setpoint/Control frame of this node (classic, standard id, 8 bytes), bytes."""
        if arrival < self._b_first:
            self._b_first = arrival
        self._host_frame(aid, self.validator.check_data(aid, data), arrival)

    def finish_batch(self, now: float) -> int:
        """End the batch: the sealed ForceCommand word answering its newest valid Encoder
        frame (-1: none), the other frames to send in ``_b_out`` (the safe command a fault
        in the batch asks for among them when there is no answer)."""
        if now - self._b_first > self.timeout:
            self.on_loop_gap(now - self._b_first, now)
        w = -1
        if self._b_newest:
            w = self._respond(self._b_x, self._b_v, self._b_counter, self._b_stamp,
                              self._b_at, now)
        if self._safe_due:
            self._safe_due = False
            if w < 0 and not any(m.arbitration_id == self._cmd_id for m in self._b_out):
                self._b_out.append(self._safe_command())
        return w

    def _encoder(self, x: float, v: float, status: int, counter: int, lost: int, stamp: float,
                 arrival: float, now: float) -> None:
        """A valid Encoder frame of the batch: supervised now, the newest one answered later."""
        self._on_feedback(x, v, status, counter, lost, arrival, now)
        if self._b_newest:
            self.superseded += 1
        self._b_newest = True
        self._b_x, self._b_v, self._b_counter = x, v, counter
        self._b_stamp, self._b_at = stamp, arrival

    def _host_frame(self, aid: int, frame: Any, arrival: float) -> None:
        if frame is None:
            self._on_host_rejected(arrival)
            return
        self.host_link.push(sv.OK)
        if aid == self._sp_id:
            self._on_setpoint(frame, arrival)
        else:
            self._b_out += self._on_control(frame, arrival)

    def on_loop_gap(self, gap: float, now: float) -> None:
        """The loop was away *gap* seconds (stalled, descheduled, SIGSTOP). Longer than the
        feedback timeout is an overrun: counted, logged (at most once a second), published."""
        if gap <= self.timeout:
            return
        self.overruns += 1
        ms = gap * 1e3
        if ms > self.overrun_max_ms:
            self.overrun_max_ms = ms
        self._event_limited("overrun", now, gap_ms=round(ms, 3),
                            timeout_ms=round(self.timeout * 1e3, 3), overruns=self.overruns)

    def on_timer(self, now: float) -> list[can.Message]:
        """Watchdog, periodic safe commands while feedback is lost, status frames."""
        out: list[can.Message] = []
        if self._fb_lost:
            if self.state == State.FAULT and now >= self._next_safe:
                out.append(self._safe_command())
                nxt = self._next_safe + self.period
                self._next_safe = nxt if nxt > now else now + self.period
        elif (self._fb_last is not None and self.state != State.INIT
              and now >= self._fb_last + self.timeout):
            self._fb_lost = True
            self.validator.reset_sequence(MsgType.ENCODER)
            silent_ms = (now - self._fb_last) * 1e3
            self._fault(Fault.FEEDBACK_TIMEOUT, "no valid encoder frame",
                        silent_ms=round(silent_ms, 3), timeout_ms=round(self.timeout * 1e3, 3))
            out.append(self._safe_command())
            self._next_safe = now + self.period
        if now >= self._next_status:
            out.append(self._status_frame())
            out.append(self._rejects_frame())
            out.append(self._health_frame())
            nxt = self._next_status + self.status_period
            self._next_status = nxt if nxt > now else now + self.status_period
        return out

    def on_sent(self, msg: can.Message, t_wall: float) -> None:
        """The loop handed *msg* to the socket at wall time *t_wall* (receive-timestamp domain)."""
        answer = msg is self._answer
        if answer:
            self._answer = None
        self.sent(msg.arbitration_id, t_wall if answer else None)

    def sent(self, aid: int, t_wall: float | None) -> None:
        """A frame under *aid* left through the socket; *t_wall*: when, if it answered the
        batch's Encoder frame (its reaction latency is then measured)."""
        self.sent_by_id[aid] = self.sent_by_id.get(aid, 0) + 1
        if self.consecutive_send_failures or self.bus_failing:
            self.consecutive_send_failures = 0
            if self.bus_failing:
                self.bus_failing = False
                olog.event(self.log, "bus_recovered", detail="send succeeded again")
        if t_wall is not None:
            lat = t_wall - self._answer_rx
            if 0.0 <= lat < 1.0:
                us = lat * 1e6
                self.latency_us.push(us)
                self.last_latency_us = us
                if lat > self.max_age:
                    self.late_answers += 1
                    self._event_limited("late_answer", t_wall, latency_ms=round(lat * 1e3, 3),
                                        max_age_ms=round(self.max_age * 1e3, 3),
                                        late_answers=self.late_answers)
            else:  # no usable receive timestamp (clock step, backend without timestamps)
                self.latency_discarded += 1

    def on_send_error(self, msg: can.Message | None, exc: BaseException, now: float) -> None:
        """A send failed: FAULT(BUS_OFF). Commands are re-sent by the normal schedule."""
        self.send_failures += 1
        self.consecutive_send_failures += 1
        if msg is self._answer:
            self._answer = None
        if not self.bus_failing:
            self.bus_failing = True
            self._fault(Fault.BUS_OFF, "send failed", error=str(exc) or type(exc).__name__)

    def on_bus_down(self, exc: BaseException, now: float) -> list[can.Message]:
        """Receiving failed (interface down, backend died): FAULT(BUS_OFF) until the bus is back.

        Returns the safe command, to be tried at once: the drive still holds the last command,
        and the TX side may well work (the loop sends it best-effort before the reopen backoff).
        """
        if not self.bus_failing:
            self.bus_failing = True
            self._fault(Fault.BUS_OFF, "receive failed", error=str(exc) or type(exc).__name__)
        return [self._safe_command()]

    def on_bus_reopened(self, description: str, after_s: float | None = None) -> None:
        self.bus_failing = False
        self.consecutive_send_failures = 0
        self.reopens += 1
        olog.event(self.log, "bus_reopened", bus=description, after_s=after_s,
                   reopens=self.reopens)

    def on_internal_error(self, exc: BaseException, now: float) -> list[can.Message]:
        """A bug in a handler must not leave the axis driven: FAULT(INTERNAL), safe command."""
        self.internal_errors += 1
        if self.internal_errors == 1:
            self.log.error("%s", olog.format_fields(
                "internal_error", error=repr(exc),
                where="".join(traceback.format_exception(exc)).strip().splitlines()[-3:]))
        self._fault(Fault.INTERNAL, "exception in a handler", error=repr(exc))
        return [self._safe_command()]

    def request_stop(self, reason: str) -> None:
        if not self.stop_requested:
            self.stop_requested = True
            self.stop_reason = reason
            olog.event(self.log, "stop_requested", reason=reason)

    def shutdown(self) -> list[can.Message]:
        """Final frames: ControllerStatus(STOPPED), then the safe command -- the last on the bus."""
        self._set_state(State.STOPPED, self.stop_reason or "shutdown")
        return [self._status_frame(), self._safe_command()]

    def status_line(self) -> str:
        """One line for systemd's STATUS= (shown by ``systemctl status``)."""
        return (f"{self.state.name} faults={fault_names(self.faults)} "
                f"regime={self._regime_name()} rejected={self.validator.total_rejected} "
                f"latency_us={self.last_latency_us:.0f} stale={self.stale} "
                f"overruns={self.overruns}")

    def stats(self) -> dict[str, Any]:
        """Counters and the reaction-latency summary (microseconds), for tools and the stats line."""
        v = self.validator
        by_reason = {r.name: v.counts[r] for r in Reject if v.counts[r]}
        return {
            "state": self.state.name,
            "faults": fault_names(self.faults),
            "cycles": self.cycles,
            "commands": self.commands,
            "safe_commands": self.safe_commands,
            "status_frames": self.status_frames,
            "rejected_total": v.total_rejected,
            "rejected_by_reason": by_reason,
            "lost_frames": v.lost_frames,
            "superseded": self.superseded,
            "stale": self.stale,
            "stale_by_drive": self.stale_by_drive,
            "overruns": self.overruns,
            "overrun_max_ms": round(self.overrun_max_ms, 3),
            "feedback_link": self.feedback_link.state.name,
            "host_link": self.host_link.state.name,
            "bus_errors": {k: n for k, n in self.bus_errors.items() if n},
            "setpoint_rejected": self.setpoint_rejected,
            "error_frames": self.error_frames,
            "foreign_frames": self.foreign_frames,
            "send_failures": self.send_failures,
            "latency_discarded": self.latency_discarded,
            "late_answers": self.late_answers,
            "latency_us": self.latency_us.summary(),
        }

    # ------------------------------------------------------------------ handlers
    def _on_feedback(self, x: float, v: float, status: int, counter: int, lost: int,
                     arrival: float, now: float) -> None:
        """Every valid Encoder frame, answered or not: supervision, watchdog, drive, limits."""
        link = self.feedback_link
        if lost:
            link.push(sv.NODATA, lost)
        if link.push(sv.OK) is LinkState.NODATA:
            self._link_fault(link, Fault.FEEDBACK_TIMEOUT, "too many encoder frames missing")
        self.last_answered = counter
        self.last_position = x
        self.last_velocity = v
        if self._fb_last is None or arrival > self._fb_last:
            self._fb_last = arrival
        if status != self.drive_status:
            # A flapping drive bit (e.g. its command timeout on a stalled bus) must not turn the
            # per-frame path into a logging loop: at most one line per second, with a count.
            if now - self._ds_log_at >= SETPOINT_LOG_INTERVAL_S:
                olog.event(self.log, "drive_status", level="warning" if status else "info",
                           old=self.drive_status, new=status,
                           changes_not_logged=self._ds_log_skipped)
                self._ds_log_at = now
                self._ds_log_skipped = 0
            else:
                self._ds_log_skipped += 1
            self.drive_status = status
        if self._fb_lost:
            self._fb_lost = False
            olog.event(self.log, "feedback_resumed", counter=counter,
                       state=self.state.name)
        if self.state is _INIT:
            self._set_state(_READY, "valid feedback")
            if self.auto_enable:
                self._set_state(_ACTIVE, "auto-enable")
        if status & _STALE_BIT and self.state is _ACTIVE:
            self.stale_by_drive += 1
            self._drive_stale_run += 1
            if self._drive_stale_run >= self.stale_max:
                self._fault(Fault.FEEDBACK_STALE, "the drive refuses our commands as stale",
                            why="the answered sample was older than the drive's bound on "
                                "arrival (a slow path before the controller's receive stamp)",
                            frames=self._drive_stale_run)
        else:
            self._drive_stale_run = 0
        if self._violation(x, v) is not None and not self.faults & _F_LIMIT:
            lim = self.limits
            self._fault(_F_LIMIT, "position/velocity limit", position=x, velocity=v,
                        position_min=lim.position_min, position_max=lim.position_max,
                        velocity_max=lim.velocity_max)

    def _respond(self, x: float, v: float, counter: int, stamp: float, arrival: float,
                 now: float) -> int:
        """The sealed ForceCommand word for the newest valid Encoder frame of a batch, if it
        is fresh (-1: no answer; an internal error puts the safe command in ``_b_out``)."""
        age = now - arrival
        if age > self.max_age:
            self.stale += 1
            self._stale_run += 1
            self._event_limited("stale_feedback", now, age_ms=round(age * 1e3, 3),
                                max_age_ms=round(self.max_age * 1e3, 3), stale=self.stale)
            if self._stale_run >= self.stale_max and self.state is not State.STOPPED:
                self._fault(Fault.FEEDBACK_STALE, "feedback too old to act on",
                            age_ms=round(age * 1e3, 3), max_age_ms=round(self.max_age * 1e3, 3),
                            frames=self._stale_run)
                self._safe_due = True
            return -1
        self._stale_run = 0
        state = self.state
        if state is _ACTIVE:
            ref = self.reference
            if not ref.running:
                ref.run(arrival)
            self._ref_used_at = arrival
            x1, x2 = ref.error(x, v, arrival)
            u, s = self._control(x1, x2)
            if u != u or s != s:
                # NaN u must never reach the wire; NaN s gives u = 0 by sign(NaN) := 0, which
                # would be an *active* zero: an uncontrolled axis with no fault. Both: a bug.
                self._safe_due = False
                self._b_out += self.on_internal_error(
                    ValueError(f"law returned u={u!r} s={s!r} at x={x!r} v={v!r}"), now)
                return -1
            U = self.U
            if u > U:
                u = U
            elif u < -U:
                u = -U
            self.regime.update(s, u)
            self.last_s = s
            w = _force_word(u, counter, False, False, self._cmd_ctr.next())
        else:
            u = 0.0
            if self._braking:
                if v > self._v_stop:
                    u = -self.U
                elif v < -self._v_stop:
                    u = self.U
                else:
                    self._braking = False
                    olog.event(self.log, "braked_to_standstill", velocity=v,
                               state=state.name)
            w = _force_word(u, counter, True, state is _FAULT, self._cmd_ctr.next())
            self.safe_commands += 1
        self.last_force = u
        self._answer_rx = stamp
        self.cycles += 1
        self.commands += 1
        self._safe_due = False
        return _seal(w, self._cmd_id)

    def _on_setpoint(self, frame: Any, now: float) -> None:
        p = frame.position
        v = frame.velocity
        ref = self.reference
        bad = self._violation(p, v)
        if bad is not None:
            self.setpoint_rejected += 1
            olog.event(self.log, "setpoint_rejected", level="warning", reason=bad,
                       kept_position=ref.position, kept_velocity=ref.velocity)
            return
        if ref.set(p, v, now):
            if self.state is _ACTIVE:
                ref.run(now)  # ACTIVE, no encoder frame since ENABLE yet: the ramp starts here
            self.regime.reset()  # a new reaching phase begins
            # A streamed trajectory must not flood the journal: at most one line per second.
            if now - self._sp_log_at >= SETPOINT_LOG_INTERVAL_S:
                olog.event(self.log, "setpoint", position=p, velocity=v,
                           changes_not_logged=self._sp_log_skipped)
                self._sp_log_at = now
                self._sp_log_skipped = 0
            else:
                self._sp_log_skipped += 1

    def _on_control(self, frame: Any, now: float) -> list[can.Message]:
        if not int(frame.target) & Target.CONTROLLER:
            return []
        cmd = frame.command
        state = self.state
        if cmd == ControlCmd.ENABLE:
            if state == State.READY:
                self._set_state(State.ACTIVE, "ENABLE")
            elif state != State.ACTIVE:
                olog.event(self.log, "enable_refused", level="warning", state=state.name,
                           faults=fault_names(self.faults),
                           reason="clear the fault first" if state == State.FAULT
                           else "no valid feedback yet")
        elif cmd == ControlCmd.DISABLE:
            if state == State.ACTIVE:
                self._braking = self.brake
                self._set_state(State.READY, "DISABLE")
                if not self._braking:
                    self._safe_due = True
        elif cmd == ControlCmd.CLEAR_FAULT:
            if state == State.FAULT:
                return self._clear_fault()
        elif cmd == ControlCmd.STOP:
            if not self.stop_requested:
                self.faults |= Fault.STOP
                self.revision += 1
            self.request_stop("STOP command")
        return []

    def _clear_fault(self) -> list[can.Message]:
        """CLEAR_FAULT: refused while a cause persists (out of limits, bus still failing)."""
        persisting = []
        x, v = self.last_position, self.last_velocity
        if self._violation(x, v) is not None:
            persisting.append(f"LIMIT (position={x:g} velocity={v:g})")
        if self.bus_failing:
            persisting.append("BUS_OFF (bus still failing)")
        if self.controller_bus_off:
            persisting.append("BUS_OFF (CAN controller bus-off, no restart seen)")
        for name, link in (("feedback", self.feedback_link), ("host", self.host_link)):
            if link.state is LinkState.INVALID or link.state is LinkState.NODATA:
                persisting.append(f"{name} link {link.state.name} (errors={link.errors} "
                                  f"missing={link.nodata} in the last {link.window} frames)")
        if persisting:
            olog.event(self.log, "clear_refused", level="warning",
                       faults=fault_names(self.faults), persisting=persisting)
            return []
        old = self.faults
        self.faults = 0
        self._stale_run = self._drive_stale_run = 0
        olog.event(self.log, "fault_cleared", faults=fault_names(old))
        if self._fb_lost or self._fb_last is None:
            self._set_state(State.INIT, "fault cleared, waiting for feedback")
        else:
            self._set_state(State.READY, "fault cleared")
            if self.auto_enable:
                self._set_state(State.ACTIVE, "auto-enable")
        return []

    def _on_feedback_rejected(self, now: float) -> None:
        """A rejected Encoder frame: bad data (ERROR), or for a counter jump beyond max_delta,
        missing data (at least max_delta frames lost, and this one is discarded)."""
        if self.validator.last_reason is Reject.WRONG_SEQUENCE:
            st = self.feedback_link.push(sv.NODATA, self._wrong_seq_lost)
        else:
            st = self.feedback_link.push(sv.ERROR)
        if st is LinkState.INVALID:
            self._link_fault(self.feedback_link, Fault.REJECT_RATE,
                             "too many rejected encoder frames")
        elif st is LinkState.NODATA:
            self._link_fault(self.feedback_link, Fault.FEEDBACK_TIMEOUT,
                             "too many encoder frames missing")

    def _on_host_rejected(self, now: float) -> None:
        if self.host_link.push(sv.ERROR) is LinkState.INVALID:
            self._link_fault(self.host_link, Fault.REJECT_RATE,
                             "too many rejected setpoint/control frames", brake=True)

    def _link_fault(self, link: sv.LinkSupervisor, bit: int, what: str,
                    brake: bool = False) -> None:
        if self.faults & bit:
            return
        v = self.validator
        last = v.last_reason
        self._fault(bit, what, link="host" if link is self.host_link else "feedback",
                    errors=link.errors, missing=link.nodata, window=link.window,
                    max_errors=link.max_error, max_missing=link.max_nodata,
                    last_reason=getattr(last, "name", last), last_detail=v.last_detail,
                    brake=brake)
        self._safe_due = True

    def _on_error_frame(self, msg: can.Message, now: float) -> None:
        """Count the error frame by reason; fault only on bus-off and (by default) on
        error-passive: warnings, protocol and ACK errors are transients CAN retries itself."""
        self.error_frames += 1
        reasons = error_reasons(msg)
        counts = self.bus_errors
        for r in reasons:
            counts[r] += 1
        cls = f"0x{msg.arbitration_id:03x}"
        if "bus_off" in reasons:
            self.controller_bus_off = True
            if not self.faults & Fault.BUS_OFF:
                self._fault(Fault.BUS_OFF, "controller bus-off (error frame)", error_class=cls)
                self._safe_due = True
            return
        if "restarted" in reasons or "error_active" in reasons:
            self.controller_bus_off = False
            olog.event(self.log, "bus_restarted", error_class=cls, reasons=reasons)
        if "error_passive" in reasons:
            if self.cfg.watchdog.bus_error_fault:
                if not self.faults & Fault.BUS_ERROR:
                    self._fault(Fault.BUS_ERROR, "CAN controller error-passive",
                                error_class=cls, data=bytes(msg.data).hex(), brake=True)
                    self._safe_due = True
                return
            reasons = [*reasons, "(watchdog.bus_error_fault is false)"]
        self._event_limited("bus_error", now, error_class=cls, reasons=reasons,
                            data=bytes(msg.data).hex())

    def _event_limited(self, name: str, now: float, **fields: Any) -> None:
        """A warning line at most once per EVENT_LOG_INTERVAL_S per event, with a count."""
        if now - self._log_at.get(name, -math.inf) >= EVENT_LOG_INTERVAL_S:
            olog.event(self.log, name, level="warning",
                       not_logged=self._log_skipped.get(name, 0), **fields)
            self._log_at[name] = now
            self._log_skipped[name] = 0
        else:
            self._log_skipped[name] = self._log_skipped.get(name, 0) + 1

    # ------------------------------------------------------------------ helpers
    def _set_state(self, new: State, reason: str) -> None:
        old = self.state
        if new == old:
            return
        self.state = new
        self.revision += 1
        if old == State.ACTIVE:
            # Halted where the controller last used it; the next ACTIVE frame resumes it.
            self.reference.halt(self._ref_used_at)
        if new == State.ACTIVE:
            self.regime.reset()  # classify this activation only
            self._braking = False
        olog.event(self.log, "state", old=old.name, new=new.name, reason=reason)

    def _fault(self, bit: int, cause: str, brake: bool = False, **detail: Any) -> None:
        """Latch *bit*, log it once, go to FAULT. The caller sends the safe command.

        *brake*: the feedback is still trusted, so ``safe_state: brake`` may stop the axis
        (also implied by the bits in _BRAKE_FAULTS); any other fault ends a braking at once.
        """
        if self.brake and (brake or bit & _BRAKE_FAULTS):
            if self.state is _ACTIVE:
                self._braking = True
        else:
            self._braking = False
        new = bit & ~self.faults
        self.faults |= bit
        if new:
            self.revision += 1
            olog.event(self.log, "fault", level="warning", cause=Fault(bit).name,
                       what=cause, state=self.state.name, faults=fault_names(self.faults),
                       **detail)
        if self.state not in (State.FAULT, State.STOPPED):
            self._set_state(State.FAULT, Fault(bit).name)

    def _safe_command(self) -> can.Message:
        self.commands += 1
        self.safe_commands += 1
        self.last_force = 0.0
        return codec.encode(codec.ForceCommand(
            force=0.0, answers=self.last_answered, safe=True,
            fault=self.state == State.FAULT or bool(self.faults & ~Fault.STOP),
            counter=self._cmd_ctr.next()), self.node_id)

    def _regime_name(self) -> str:
        r = self.regime.regime
        return getattr(r, "name", str(r))

    def _status_frame(self) -> can.Message:
        self.status_frames += 1
        return codec.encode(codec.ControllerStatus(
            state=int(self.state), faults=int(self.faults), regime=int(self.regime.regime),
            safe=self.state != State.ACTIVE, rejected_total=self.validator.total_rejected,
            latency_us=int(self.last_latency_us), counter=self._status_ctr.next()), self.node_id)

    def _health_frame(self) -> can.Message:
        return codec.encode(codec.ControllerHealth(
            feedback_link=int(self.feedback_link.state), host_link=int(self.host_link.state),
            overruns=self.overruns, stale=self.stale, superseded=self.superseded,
            counter=self._health_ctr.next()), self.node_id)

    def _rejects_frame(self) -> can.Message:
        reason = self._reasons[self._reason_i]
        self._reason_i = (self._reason_i + 1) % len(self._reasons)
        return codec.encode(codec.ControllerRejects(
            reason=int(reason), count=self.validator.counts[reason],
            counter=self._rejects_ctr.next()), self.node_id)


# ====================================================================== the RT loop
class LoopHooks:
    """Test seams for :func:`run` (all optional). ``on_frame`` runs in the loop thread before the
    core sees a frame -- a slow hook *is* a stalled loop, which must stop the watchdog pings."""

    def __init__(self, on_frame: Callable[[can.Message], None] | None = None,
                 on_iteration: Callable[[], None] | None = None) -> None:
        self.on_frame = on_frame
        self.on_iteration = on_iteration


def _is_dead_bus_error(exc: BaseException) -> bool:
    """Errors after which the backend will not work again without reopening it."""
    import errno as _errno
    code = getattr(exc, "errno", None) or getattr(exc, "error_code", None)
    cause = exc.__cause__
    if code is None and isinstance(cause, OSError):
        code = cause.errno
    if code in (_errno.EBADF, _errno.ENODEV, _errno.ENXIO):
        return True
    return "closed" in str(exc).lower()


def run(bus: can.BusABC, core: ControllerCore, notifier: Any = None, *,
        duration: float | None = None, stop: threading.Event | None = None,
        reopen: Callable[[], can.BusABC] | None = None,
        clock: Callable[[], float] = time.monotonic, wall: Callable[[], float] = time.time,
        hooks: LoopHooks | None = None, log: Any = None,
        sleep: Callable[[float], None] = time.sleep, lean: bool | None = None) -> int:
    """Run the controller loop on *bus* until *stop* is set, STOP arrives or *duration* ends.

    Returns 0. Never raises on bus errors: a failing send/recv latches FAULT(BUS_OFF), the loop
    keeps going and, when the backend is gone, reopens it via *reopen* with backoff. On exit:
    STOPPING=1, final status + safe command (last frame on the bus), drained, bus shut down --
    also when the loop itself raises (a bug outside the handlers), which is then re-raised.

    Each wake-up: block in ``recv`` until a frame or the core's next deadline, then take
    everything queued without blocking (at most MAX_DRAIN frames), sample the wall-monotonic
    clock offset once, and hand the batch to :meth:`ControllerCore.on_frames` as
    ``(arrival, msg)``. A timed wake-up later than the feedback timeout is an overrun. The
    reopen backoff (REOPEN_BACKOFF_S) only starts over once a frame was received again: a
    reopen that "succeeds" on a link that is down (bind works there) does not reset it.

    *lean*: drive a SocketCAN bus' raw socket through :class:`otsm_rt.lean.LeanPort` (same
    batch protocol, no can.Message; see that module). None (auto): on SocketCAN yes, on every
    other backend the generic path; False forces the generic path.
    """
    log = log if log is not None else _log
    stop = stop if stop is not None else threading.Event()
    on_frame = hooks.on_frame if hooks is not None else None
    on_iter = hooks.on_iteration if hooks is not None else None
    wd = None
    if notifier is not None and getattr(notifier, "enabled", False):
        wd = getattr(notifier, "watchdog_interval_s", None)
    recv = bus.recv
    send = bus.send
    now = clock()
    core.start(now)
    end = now + duration if duration is not None else math.inf
    next_ping = now
    revision = core.revision
    backoff_i = 0
    batch: list[can.Message] = []
    use_lean = lean is not False

    def port_for(b: can.BusABC) -> LeanPort | None:
        if not (use_lean and lean_capable(b)):
            return None
        return LeanPort(b.socket, core._cmd_id, MAX_DRAIN, clock=clock, wall=wall)

    port = port_for(bus)
    n = 0

    def transmit(msgs: Sequence[can.Message], now: float) -> None:
        nonlocal dead
        for m in msgs:
            try:
                send(m)
            except (can.CanError, OSError, ValueError) as exc:
                core.on_send_error(m, exc, now)
                if _is_dead_bus_error(exc) or (core.consecutive_send_failures
                                               >= SEND_FAILURES_BEFORE_REOPEN):
                    dead = True
            else:
                core.on_sent(m, wall())

    def transmit_answer(p: LeanPort, w: int, now: float) -> None:
        nonlocal dead
        try:
            p.send_answer(w)
        except OSError as exc:
            core.on_send_error(None, exc, now)
            if _is_dead_bus_error(exc) or (core.consecutive_send_failures
                                           >= SEND_FAILURES_BEFORE_REOPEN):
                dead = True
        else:
            core.sent(core._cmd_id, p.sent_at())

    dead = False
    crashed: BaseException | None = None
    if notifier is not None:
        notifier.ready(core.status_line())
    olog.event(log, "running", bus=describe(bus), node_id=core.node_id,
               path="lean" if port is not None else "generic",
               period_ms=core.period * 1e3, timeout_ms=round(core.timeout * 1e3, 3),
               max_feedback_age_ms=round(core.max_age * 1e3, 3),
               safe_state="brake" if core.brake else "zero",
               auto_enable=core.auto_enable,
               watchdog_interval_s=wd, notify=bool(notifier is not None
                                                    and getattr(notifier, "enabled", False)))
    try:
        while True:
            if stop.is_set():
                core.request_stop("signal")
            if core.stop_requested or now >= end:
                if now >= end and not core.stop_requested:
                    core.request_stop("duration elapsed")
                break
            if dead:
                bus, dead, backoff_i = _recover(bus, core, reopen, backoff_i, stop, notifier, wd,
                                                clock, log, sleep)
                recv = bus.recv
                send = bus.send
                port = port_for(bus)
                now = clock()
                next_ping = now
                continue
            deadline = core.next_deadline()
            if next_ping < deadline and wd is not None:
                deadline = next_ping
            if end < deadline:
                deadline = end
            timeout = deadline - now
            if timeout > MAX_RECV_TIMEOUT_S:
                timeout = MAX_RECV_TIMEOUT_S
            elif timeout < 0.0:
                timeout = 0.0
            t_wait = now
            rx_exc: BaseException | None = None
            batch.clear()
            n = 0
            try:
                if port is not None:
                    n = port.drain(timeout)
                else:
                    msg = recv(timeout)
                    if msg is not None:
                        batch.append(msg)
                        while len(batch) < MAX_DRAIN:
                            m = recv(0.0)
                            if m is None:
                                break
                            batch.append(m)
                        n = len(batch)
            except Exception as exc:  # any receive failure is a bus failure, never a crash
                rx_exc = exc
                if port is None:
                    n = len(batch)
            now = clock() if port is None else port.now()
            if not n:
                if rx_exc is not None:
                    for m in core.on_bus_down(rx_exc, now):
                        try:  # best effort; success is not "recovered" (receiving failed)
                            send(m)
                        except Exception as send_exc:
                            core.on_send_error(m, send_exc, now)
                    dead = True
                    continue
                late = now - t_wait - timeout
                if late > core.timeout:
                    core.on_loop_gap(late, now)
            else:
                backoff_i = 0  # frames flow again: the next failure starts the backoff over
            try:
                if n and port is not None:
                    if on_frame is not None:  # a test seam: it sees the frames as messages
                        for i in range(n):
                            on_frame(port.message(i))
                        now = port.now()
                    core.clock_offset = port.offset
                    out, w = port.feed(core, n, now)
                    if out:
                        transmit(out, now)
                    if w >= 0:
                        transmit_answer(port, w, now)
                elif n:
                    if on_frame is not None:
                        for m in batch:
                            on_frame(m)
                        now = clock()
                    core.clock_offset = wall() - now
                    arrival = core.arrival
                    out = core.on_frames([(arrival(m, now), m) for m in batch], now)
                    if out:
                        transmit(out, now)
                if rx_exc is not None:  # the drain failed after those frames: safe at once
                    transmit(core.on_bus_down(rx_exc, now), now)
                    dead = True
                    continue
                if now >= core.next_deadline():
                    out = core.on_timer(now)
                    if out:
                        transmit(out, now)
            except Exception as exc:  # a bug must not leave the axis driven
                transmit(core.on_internal_error(exc, now), now)
            if wd is not None and now >= next_ping and core.healthy:
                notifier.watchdog()
                next_ping = now + wd
            if core.revision != revision:
                revision = core.revision
                if notifier is not None:
                    notifier.status(core.status_line())
            if on_iter is not None:
                on_iter()
    except KeyboardInterrupt:  # run() used without rt.install_stop_handlers()
        core.request_stop("KeyboardInterrupt")
    except BaseException as exc:  # a bug in the loop itself: still end with the safe command
        crashed = exc
        core.request_stop(f"loop error: {exc!r}")
    # -------------------------------------------------------------- shutdown
    if notifier is not None:
        notifier.stopping(f"stopping: {core.stop_reason}")
    final = core.shutdown()
    confirmed = send_final(bus, final)  # tried even on a failing bus; never raises
    if confirmed:
        count_ids(core.sent_by_id, final)
    olog.event(log, "stopped", reason=core.stop_reason, safe_command_confirmed=confirmed,
               faults=fault_names(core.faults))
    try:
        bus.shutdown()
    except Exception as exc:
        olog.event(log, "bus_shutdown_failed", level="warning", error=repr(exc))
    if crashed is not None:
        raise crashed
    return 0


def _recover(bus: can.BusABC, core: ControllerCore, reopen: Callable[[], can.BusABC] | None,
             backoff_i: int, stop: threading.Event, notifier: Any, wd: float | None,
             clock: Callable[[], float], log: Any,
             sleep: Callable[[float], None] = time.sleep) -> tuple[can.BusABC, bool, int]:
    """Wait one backoff step (pinging: the loop is alive), then reopen the bus if we can.

    The step index only grows here; :func:`run` sets it back to 0 when a frame arrives.
    """
    delay = REOPEN_BACKOFF_S[min(backoff_i, len(REOPEN_BACKOFF_S) - 1)]
    t_end = clock() + delay
    while not stop.is_set() and not core.stop_requested:
        left = t_end - clock()
        if left <= 0:
            break
        if wd is not None and core.healthy:
            notifier.watchdog()
        sleep(min(left, wd if wd is not None else left, MAX_RECV_TIMEOUT_S))
    if stop.is_set() or core.stop_requested:
        return bus, True, backoff_i
    if reopen is None:
        return bus, False, backoff_i + 1      # retry the same bus (transient error)
    try:
        bus.shutdown()
    except Exception:
        pass
    try:
        new = reopen()
    except Exception as exc:
        olog.event(log, "bus_reopen_failed", level="warning", error=str(exc), retry_in_s=delay)
        return bus, True, backoff_i + 1
    core.on_bus_reopened(describe(new), delay)
    return new, False, backoff_i + 1
