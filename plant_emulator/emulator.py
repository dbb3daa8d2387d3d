"""The plant emulator: the perturbed axis m*x'' = u + xi as a node on the CAN bus.

Two parts, so the physics and the protocol are testable without a bus or a real clock:

* :class:`EmulatorCore` -- no I/O. Plant + perturbation + encoder model + command zero-order hold
  + command timeout + fault injection. :meth:`EmulatorCore.on_command_frames` takes the frames
  received since the last tick, :meth:`EmulatorCore.tick` advances one grid period and returns
  the frames to send.
* :func:`run` -- the only loop: wait for the absolute deadline (``PeriodicScheduler`` on
  CLOCK_MONOTONIC; never ``sleep(period)``), drain the bus without blocking, tick, send.

Timing semantics of one tick ``k`` (grid time ``t_k = k*period`` after the first tick):

1. the newest valid ``ForceCommand`` received since tick ``k-1`` becomes the held command (ZOH);
2. the plant is integrated over ``(t_(k-1), t_k]`` with that command and the perturbation
   (``1 + missed`` sub-steps of one period after missed periods, so plant time never falls
   behind the grid and nothing is sent twice -- no catch-up bursts; the core's ``index`` is then
   the grid point the wake-up happened in, the scheduler's tick index + missed);
3. ``Encoder`` (the encoder model's view of ``x(t_k)``), ``EmulatorDebug`` (xi and the applied
   force of the last sub-step) and, at ``status_rate_hz``, ``EmulatorStatus`` + one
   ``EmulatorFaults`` frame (round-robin over FaultKind) go out.

Tick 0 publishes the initial state without integrating. So a controller answering encoder frame
``k`` before tick ``k+1`` closes exactly the discrete loop ``x_(k+1) = f(x_k, u(x_k))`` of the
reference examples, with no extra sample of delay.

Command timeout (a real drive's watchdog; moteus and ODrive do the same): when no valid command
arrived for ``command_timeout_periods`` periods the emulator applies u = 0 and flags
``COMMAND_TIMEOUT`` in the state and in every frame's status bits. Before the first command ever
arrives the plant is likewise held at u = 0 and flagged ``COMMAND_TIMEOUT`` (state and flag bit;
:attr:`EmulatorCore.never_commanded` tells the two apart). It is not counted as a timeout
*event*: ``timeouts`` counts transitions from commanded to timed out.
On each timeout the command validator's sequence is reset, so the first command after it is
accepted as fresh. The timeout is measured in grid periods, like a drive's watchdog in time: a
wake-up that missed periods integrates the held command only over the sub-steps still inside
the timeout and u = 0 over the rest. (So a stall of the emulator itself longer than the timeout
also times the command out -- its stats line shows it as ``late_ticks``/``missed_periods``.)

The drive disarms itself (ODrive's watchdog; moteus' timeout modes): after a command timeout
it stays at u = 0 -- flagged COMMAND_TIMEOUT -- until it has seen ``arm_commands`` valid, fresh
commands in a row whose alive counters follow each other (+1); the last of them is the first
applied again. (At start the first command arms it at once: there is no stale stream yet.)
A command is *fresh* when the Encoder frame it answers (``answers``) was sent at most
``stale_command_periods`` ticks before the tick it would act on: the drive keeps, per alive
counter, the sample tick of the last frame it sent with it, so it times the whole round trip
-- which no receive timestamp on the controller's side can (a frame delayed before it reaches
the bus looks fresh there). A stale command is refused, counted (``stale_commands``), breaks
an arming run, and sets DriveStatus.STALE_COMMANDS in the next Encoder frame (EmuFlag
STALE_COMMANDS in EmulatorStatus). So a burst of stale commands can never reach the plant --
within the reach of a 4-bit counter: an answer 16 ticks older names the same counter as a
fresh one (the controller answers only its newest frame, so it does not send such bursts).

Received frames with another id are ignored; a ``ForceCommand`` that fails
:class:`~otsm_rt.validate.RxValidator` (CRC, counter, DLC, range...) is counted by reason and
never applied; the applied force is clamped to ``+-force_bound`` by the plant (actuator
saturation). Measurements outside the Encoder frame's range are clipped and flagged
(:data:`ENCODER_CLIPPED`) rather than crashing the loop.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterable
from typing import Any

import can

from otsm_rt import codec
from otsm_rt.clock import NS_PER_S, PeriodicScheduler, Tick
from otsm_rt.codec import (
    AliveCounter,
    DriveStatus,
    EmuFlag,
    EmulatorDebug,
    EmulatorFaults,
    EmulatorStatus,
    EmuState,
    FaultKind,
    MsgType,
    Reject,
)
from otsm_rt.config import PlantConfig
from otsm_rt.log import format_fields
from otsm_rt.stats import Ring, count_ids, format_id_counts
from otsm_rt.validate import RxValidator
from plant_emulator.encoder import Encoder as EncoderModel
from plant_emulator.faults import CORRUPT, DROP, PASS, REPEAT, SILENT, FaultInjector, FaultPlan
from plant_emulator.perturbations import build_perturbation
from plant_emulator.plant import Plant

__all__ = [
    "DEFAULT_RING",
    "ENCODER_CLIPPED",
    "EmulatorCore",
    "format_stats",
    "run",
]

#: Default lateness ring: the last 2^17 ticks (131 s at 1 kHz), 1 MiB.
DEFAULT_RING = 1 << 17

#: Frames drained per tick at most (the rest waits for the next tick): a babbling node on the
#: bus must not stretch one tick without bound.
MAX_DRAIN = 256


#: Encoder.status bit 3 (bits 0-2 are :class:`otsm_rt.codec.EmuFlag`): the measurement did not
#: fit the frame's range (position +-134.2, velocity +-52.4) and was clipped to it.
ENCODER_CLIPPED = int(DriveStatus.CLIPPED)

_P_LO, _P_HI = codec.POSITION_MIN, codec.POSITION_MAX
_V_LO, _V_HI = codec.VELOCITY_MIN, codec.VELOCITY_MAX
_A_LO, _A_HI = codec.APPLIED_FORCE_MIN, codec.APPLIED_FORCE_MAX
_XI_LIM = codec.FLOAT_LIMIT


_F_TIMEOUT = int(EmuFlag.COMMAND_TIMEOUT)
_F_IGNORING = int(EmuFlag.IGNORING_COMMANDS)
_F_SILENT = int(EmuFlag.SILENT)
_F_STALE = int(EmuFlag.STALE_COMMANDS)
_DS_STALE = int(DriveStatus.STALE_COMMANDS)
_DS_FROM_FLAGS = int(DriveStatus.COMMAND_TIMEOUT | DriveStatus.IGNORING_COMMANDS)


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


class EmulatorCore:
    """The emulated drive without I/O: feed it received frames and grid ticks, send what it returns.

    The list returned by :meth:`tick` is reused on the next tick (no per-tick list allocation):
    send its frames before calling :meth:`tick` again.
    """

    def __init__(self, cfg: PlantConfig, plan: FaultPlan | None = None,
                 ring_capacity: int = DEFAULT_RING) -> None:
        self.cfg = cfg
        self.node_id = cfg.node_id
        self.period_s = cfg.period_s
        self.period_ns = round(cfg.period_s * NS_PER_S)
        self.plant = Plant.from_config(cfg)
        self.perturbation = build_perturbation(cfg.perturbations, cfg.seed)
        self.encoder = EncoderModel.from_config(cfg.encoder, cfg.seed)
        self.plan = plan if plan is not None else FaultPlan.from_config(cfg.faults, cfg.period_s)
        self.faults = FaultInjector(self.plan, cfg.period_s, cfg.seed)
        #: Injected faults by FaultKind (index int(kind)); the same list as ``faults.injected``.
        self.injected = self.faults.injected
        self.validator = RxValidator(cfg.node_id, [MsgType.FORCE_COMMAND])
        self.lateness = Ring(ring_capacity)  # ns, one sample per tick

        self._cmd_id = codec.frame_id(cfg.node_id, MsgType.FORCE_COMMAND)
        self._ctr_encoder = AliveCounter()
        self._ctr_debug = AliveCounter()
        self._ctr_status = AliveCounter()
        self._ctr_faults = AliveCounter()
        self._last_valid_counter: int | None = None
        self._timeout_periods = float(cfg.command_timeout_periods)
        self._stale_periods = float(cfg.stale_command_periods)
        self._arm_commands = int(cfg.arm_commands)
        self._enc_sent_at = [-(1 << 30)] * 16  # per alive counter: sample tick of the last sent
        self._enc_id = codec.frame_id(cfg.node_id, MsgType.ENCODER)
        self._armed = True               # the first command ever arms at once
        self._arm_run = 0                # fresh in-sequence commands seen while disarmed
        self._last_cmd_counter: int | None = None
        self._stale_seen = False         # a stale command refused since the last tick
        self._status_every = max(1, round(1.0 / (cfg.status_rate_hz * cfg.period_s)))
        self._next_status = 0
        self._fault_kinds = tuple(FaultKind)
        self._fault_rr = 0
        self._random_faults = (self.plan.drop_fraction > 0 or self.plan.corrupt_crc_fraction > 0
                               or self.plan.repeat_counter_fraction > 0)
        self._out: list[can.Message] = []

        self.index = -1  # grid index of the last tick
        self.state = EmuState.INIT
        self.last_running_state = EmuState.INIT  # the state before stop()
        self.flags = 0  # EmuFlag bits of the last tick
        self._pending = None  # newest valid ForceCommand since the last tick
        self._since: int | None = None  # periods since the last fresh command; None: never
        self._timed_out = True
        self.u_held = 0.0  # the last valid command as received
        self.u_applied = 0.0  # the force actually applied over the last sub-step
        self.xi = 0.0  # the perturbation over the last sub-step
        self.last_answers: int | None = None

        # counters for the stats line and the status frames
        self.ticks = 0
        self.missed_periods = 0  # grid points skipped
        self.late_ticks = 0  # wake-ups one period or more late (each skipped >= 1 point)
        self.commands_received = 0  # valid ForceCommand frames
        self.commands_applied = 0  # ticks that took a fresh command
        self.commands_superseded = 0  # valid commands replaced by a newer one before a tick
        self.timeouts = 0  # transitions commanded -> timed out
        self.stale_commands = 0  # valid commands refused: they answered too old a sample
        self.arming_refused = 0  # fresh commands not applied while re-arming after a timeout
        self.rearms = 0  # times the drive armed again after a timeout
        self.timeout_ticks = 0  # ticks spent with u forced to 0 (including before the first)
        self.rx_other = 0  # frames with another id (not for this drive), ignored
        self.rx_error_frames = 0
        self.rx_errors = 0  # receive calls that failed (set by the loop)
        self.tx_frames = 0  # frames handed out by tick() (the loop counts send failures)
        self.out_by_id: dict[int, int] = {}  # frames handed out by tick() and stop(), by id
        self.tx_errors = 0  # set by the loop
        self.saturated_ticks = 0  # ticks with a held command beyond +-force_bound (clamped)
        self.encoder_clipped = 0  # Encoder frames clipped to the frame's range
        self.encoder_not_finite = 0  # Encoder frames not sent: non-finite state
        self._missed_since_status = 0
        self._lat_max_since_status = 0
        self.lateness_max_ns = 0
        self.lateness_max_tick: int | None = None  # which wake-up (0-based) was the worst

    # ------------------------------------------------------------------------------------------
    def on_command_frames(self, msgs: Iterable[can.Message], now_ns: int = 0) -> None:
        """Take the frames received since the last tick; keep the newest valid ForceCommand.

        Frames with other ids are ignored (counted in ``rx_other``); a command frame that fails
        validation is counted by reason in ``validator`` and never applied.
        """
        cmd_id = self._cmd_id
        ignore = self.plan.ignore_commands
        validator = self.validator
        for m in msgs:
            if m.is_error_frame:
                self.rx_error_frames += 1
                continue
            if m.arbitration_id != cmd_id:
                self.rx_other += 1
                continue
            if ignore:
                self.faults.ignore_command()
                continue
            frame = validator.check(m)
            if frame is None:
                continue
            self.commands_received += 1
            c = frame.counter
            last = self._last_cmd_counter
            self._last_cmd_counter = c
            if self.index + 1 - self._enc_sent_at[frame.answers] > self._stale_periods:
                self.stale_commands += 1
                self._stale_seen = True
                self._arm_run = 0
                continue
            if not self._armed:
                self._arm_run = self._arm_run + 1 if last is not None and (c - last) & 15 == 1 \
                    else 1
                if self._arm_run < self._arm_commands:
                    self.arming_refused += 1
                    continue
                self._armed = True
                self.rearms += 1
            if self._pending is not None:
                self.commands_superseded += 1
            self._pending = frame

    # ------------------------------------------------------------------------------------------
    def tick(self, now_ns: int = 0, missed: int = 0, lateness_ns: int = 0) -> list[can.Message]:
        """Advance to the next grid point (``1 + missed`` periods) and return the frames to send.

        *now_ns* is the tick's deadline on the grid (informational), *missed* the grid points the
        scheduler skipped, *lateness_ns* how late the wake-up was (recorded in :attr:`lateness`).
        """
        steps = 1 + missed if missed > 0 else 1
        first = self.index < 0
        index = 0 if first else self.index + steps
        self.index = index
        self.ticks += 1
        if missed > 0:
            self.missed_periods += missed
            self.late_ticks += 1
            self._missed_since_status += missed
        self.lateness.push(lateness_ns)
        if lateness_ns > self._lat_max_since_status:
            self._lat_max_since_status = lateness_ns
            if lateness_ns > self.lateness_max_ns:
                self.lateness_max_ns = lateness_ns
                self.lateness_max_tick = self.ticks - 1

        # 1. command: zero-order hold of the newest valid one, or the timeout
        cmd = self._pending
        s0 = self._since
        held_steps = steps  # sub-steps that still get the held command
        if cmd is not None:
            self._pending = None
            self.u_held = cmd.force
            self.last_answers = cmd.answers
            self._since = 0
            self.commands_applied += 1
        elif s0 is not None and not first:
            self._since = s0 + steps
            # sub-step j (1-based) is period s0 + j without a command: held while < timeout,
            # so a tick that missed periods times out in the right sub-step, not for all of them
            if self._since >= self._timeout_periods:
                held_steps = max(0, min(steps, math.ceil(self._timeout_periods - s0) - 1))
        timed_out = self._since is None or self._since >= self._timeout_periods
        if timed_out:
            if not self._timed_out and self._since is not None:
                self.timeouts += 1
                self.validator.reset_sequence(MsgType.FORCE_COMMAND)
                self._armed = False  # disarmed until arm_commands fresh in-sequence commands
                self._arm_run = 0
            self.timeout_ticks += 1
        self._timed_out = timed_out
        u = 0.0 if timed_out else self.u_held
        u_held = self.u_held if self._since is not None else 0.0

        # 2. physics over (t_(k-1), t_k]
        plant = self.plant
        dt = self.period_s
        if not first:
            pstep = self.perturbation.step
            pstep_plant = plant.step
            xi = 0.0
            ua = 0.0
            for j in range(steps):
                xi = pstep(plant.t, plant.x, plant.v, dt)
                ua = pstep_plant(u_held if j < held_steps else u, xi, dt)
            plant.t = index * dt  # re-anchor: no float drift of the time base over long runs
            self.xi = xi
            self.u_applied = ua
        pos, vel = self.encoder.measure(plant.x, plant.v, dt * steps)

        # 3. state and flags
        silent = self.faults.is_silent(index)
        flags = _F_TIMEOUT if timed_out else 0
        if self.plan.ignore_commands:
            flags |= _F_IGNORING
        if self._stale_seen:
            self._stale_seen = False
            flags |= _F_STALE
        if silent:
            flags |= _F_SILENT
            self.state = EmuState.SILENT
        elif timed_out:
            self.state = EmuState.COMMAND_TIMEOUT
        else:
            self.state = EmuState.RUNNING
        self.flags = flags
        if abs(self.u_held) > plant.force_bound and not timed_out:
            self.saturated_ticks += 1

        # 4. frames
        out = self._out
        out.clear()
        inj = self.faults
        node = self.node_id
        action = inj.decide(index, self._last_valid_counter is not None) \
            if (self._random_faults or silent) else PASS
        enc_msg = None
        # the alive counter advances for every frame produced (also dropped, corrupted or
        # silenced ones, as drive firmware would); a repeat re-uses the last valid one
        counter = self._last_valid_counter if action == REPEAT else self._ctr_encoder.next()
        if action != DROP and action != SILENT:
            status = (flags & _DS_FROM_FLAGS) | (_DS_STALE if flags & _F_STALE else 0)
            enc_msg = self._encoder_frame(pos, vel, status, counter)
        if enc_msg is not None:
            if action == CORRUPT:
                inj.corrupt(enc_msg)
            elif action == PASS:
                self._last_valid_counter = counter
        inj.delay(index, enc_msg, silent, out)
        if out:  # only Encoder frames so far: what the drive will accept answers to
            sampled = index - self.plan.delay_periods
            sent_at = self._enc_sent_at
            for m in out:
                sent_at[m.data[1] & 0x0F] = sampled
        if not silent:
            if self.cfg.debug_frames:
                xi = self.xi
                if not -_XI_LIM <= xi <= _XI_LIM:  # NaN too: the frame is a trace, not physics
                    xi = _clip(xi, -_XI_LIM, _XI_LIM) if xi == xi else 0.0
                ua = self.u_applied
                if not _A_LO <= ua <= _A_HI:
                    ua = _clip(ua, _A_LO, _A_HI)
                out.append(codec.encode(EmulatorDebug(xi, ua, self._ctr_debug.next()), node))
            if index >= self._next_status:
                self._next_status = (index // self._status_every + 1) * self._status_every
                out.extend(self._status_frames())
        inj.flood(index, silent, out)
        self.tx_frames += len(out)
        count_ids(self.out_by_id, out)
        return out

    def _encoder_frame(self, pos: float, vel: float, flags: int, counter: int
                       ) -> can.Message | None:
        # flags: the DriveStatus bits of this frame (bit 3, clipped, is added here)
        """The Encoder frame; a measurement outside the frame's range is clipped and flagged
        (ENCODER_CLIPPED), a non-finite one is not sent (counted in ``encoder_not_finite``)."""
        if not (_P_LO <= pos <= _P_HI and _V_LO <= vel <= _V_HI):
            if not (math.isfinite(pos) and math.isfinite(vel)):
                self.encoder_not_finite += 1
                return None
            pos = _clip(pos, _P_LO, _P_HI)
            vel = _clip(vel, _V_LO, _V_HI)
            flags |= ENCODER_CLIPPED
            self.encoder_clipped += 1
        return codec.encode(codec.Encoder(pos, vel, flags, counter), self.node_id)

    def _status_frames(self) -> list[can.Message]:
        """EmulatorStatus (lateness_max_us: the worst wake-up since the previous status frame)
        and one EmulatorFaults frame, round robin over FaultKind."""
        st = EmulatorStatus(int(self.state), self.flags, self.missed_periods,
                            self._lat_max_since_status // 1000, self._ctr_status.next())
        self._missed_since_status = 0
        self._lat_max_since_status = 0
        kind = self._fault_kinds[self._fault_rr]
        self._fault_rr = (self._fault_rr + 1) % len(self._fault_kinds)
        ft = EmulatorFaults(int(kind), self.injected[kind], self._ctr_faults.next())
        return [codec.encode(st, self.node_id), codec.encode(ft, self.node_id)]

    def stop(self) -> list[can.Message]:
        """Enter STOPPED; return the frames to send last: EmulatorStatus (state STOPPED) and the
        EmulatorFaults count of every kind, so a listener has the complete injected totals."""
        if self.state != EmuState.STOPPED:
            self.last_running_state = self.state
        self.state = EmuState.STOPPED
        st = EmulatorStatus(int(EmuState.STOPPED), self.flags & ~_F_SILENT,
                            self.missed_periods, self._lat_max_since_status // 1000,
                            self._ctr_status.next())
        out = [codec.encode(st, self.node_id)]
        for kind in self._fault_kinds:
            out.append(codec.encode(
                EmulatorFaults(int(kind), self.injected[kind], self._ctr_faults.next()),
                self.node_id))
        count_ids(self.out_by_id, out)
        return out

    # ------------------------------------------------------------------------------------------
    @property
    def timed_out(self) -> bool:
        """u is forced to 0 (command timeout, or no command yet)."""
        return self._timed_out

    @property
    def never_commanded(self) -> bool:
        """No valid command has been applied since start."""
        return self._since is None

    def summary(self) -> dict[str, Any]:
        """Everything for the final stats line (flat, stable key order, JSON-able)."""
        p50, p99, p999 = self.lateness.percentiles((50.0, 99.0, 99.9))
        mx = self.lateness.max_all

        def us(v: float) -> float | None:
            return None if v != v else round(v / 1000.0, 1)

        out: dict[str, Any] = {
            "ticks": self.ticks,
            "missed_periods": self.missed_periods,
            "late_ticks": self.late_ticks,
            "lateness_p50_us": us(p50),
            "lateness_p99_us": us(p99),
            "lateness_p999_us": us(p999),
            "lateness_max_us": us(mx),
            "lateness_max_tick": self.lateness_max_tick,
            "commands_applied": self.commands_applied,
            "commands_received": self.commands_received,
            "commands_superseded": self.commands_superseded,
            "timeouts": self.timeouts,
            "timeout_ticks": self.timeout_ticks,
            "stale_commands": self.stale_commands,
            "arming_refused": self.arming_refused,
            "rearms": self.rearms,
            "rejected": self.validator.total_rejected,
        }
        counts = self.validator.counts
        for r in Reject:
            if int(r) < len(counts) and counts[r]:
                out[f"rejected_{r.name.lower()}"] = counts[r]
        for k in FaultKind:
            out[f"injected_{k.name.lower()}"] = self.injected[k]
        out.update(
            saturated_ticks=self.saturated_ticks,
            encoder_clipped=self.encoder_clipped,
            encoder_not_finite=self.encoder_not_finite,
            tx_frames=self.tx_frames,
            tx_errors=self.tx_errors,
            frames_out=format_id_counts(self.out_by_id),
            rx_other=self.rx_other,
            rx_error_frames=self.rx_error_frames,
            rx_errors=self.rx_errors,
            state=EmuState(self.state).name,
            last_state=EmuState(self.last_running_state if self.state == EmuState.STOPPED
                                else self.state).name,
            position=self.plant.x,
            velocity=self.plant.v,
        )
        return out


def format_stats(summary: dict[str, Any]) -> str:
    """The final stats line: ``event=stats ticks=... missed_periods=... lateness_p50_us=...``."""
    return format_fields("stats", **summary)


# ----------------------------------------------------------------------------------------------
def run(bus: can.BusABC, core: EmulatorCore, scheduler: PeriodicScheduler, *,
        duration_s: float | None = None,
        stop: threading.Event | None = None,
        notifier: Any = None,
        on_tick: Callable[[Tick, list[can.Message]], None] | None = None,
        status_interval_s: float = 1.0,
        max_drain: int = MAX_DRAIN) -> int:
    """The emulator loop until *stop* is set or *duration_s* of grid time has passed.

    Per tick: sleep until the absolute deadline, drain the bus without blocking
    (``recv(timeout=0)`` until None, at most *max_drain* frames), :meth:`EmulatorCore.tick`,
    send. A send or receive failure (ENOBUFS, ENETDOWN...) is counted in ``core.tx_errors`` /
    ``core.rx_errors``, never fatal: the plant keeps its schedule (and times out the command).
    *notifier* (:class:`otsm_rt.sdnotify.Notifier`) gets watchdog pings while the loop runs and a
    STATUS line every *status_interval_s*. *on_tick(tick, sent)* is a hook for tests and benches.
    Returns the number of ticks run.
    """
    limit = None
    if duration_s is not None:
        limit = max(1, round(duration_s / core.period_s))  # grid indices 0 .. limit-1
    recv = bus.recv
    send = bus.send
    rx: list[can.Message] = []
    status_every = max(1, round(status_interval_s / core.period_s))
    next_status = status_every
    is_set = stop.is_set if stop is not None else (lambda: False)
    wd = notifier.watchdog_if_due if notifier is not None else None
    n = 0
    while not is_set():
        t = scheduler.wait_next()
        if limit is not None and t.index >= limit:
            break
        rx.clear()
        try:
            for _ in range(max_drain):
                m = recv(timeout=0)
                if m is None:
                    break
                rx.append(m)
        except (can.CanError, OSError):  # e.g. the interface went down: keep the schedule
            core.rx_errors += 1
        if rx:
            core.on_command_frames(rx, t.woke_ns)
        out = core.tick(t.deadline_ns, t.missed, t.lateness_ns)
        for m in out:
            try:
                send(m)
            except (can.CanError, OSError):
                core.tx_errors += 1
        n += 1
        if on_tick is not None:
            on_tick(t, out)
        if wd is not None:
            wd(t.woke_ns)
            if t.index >= next_status:
                next_status = t.index + status_every
                notifier.status(_status_text(core))
        if limit is not None and core.index >= limit - 1:  # the plant reached the end
            break
    return n


def _status_text(core: EmulatorCore) -> str:
    return (f"{EmuState(core.state).name.lower()} ticks={core.ticks} "
            f"missed={core.missed_periods} x={core.plant.x:.6g} u={core.u_applied:.3g}")
