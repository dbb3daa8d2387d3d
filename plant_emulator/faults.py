"""Seeded fault injection for the plant emulator: what a flaky drive or a bad bus does on purpose.

The bench uses it to prove that the controller *detects* every fault: each injected fault is
counted by :class:`~otsm_rt.codec.FaultKind` in :attr:`FaultInjector.injected`, published in
``EmulatorFaults`` frames and in the emulator's final stats line, so a test can compare what was
injected with what the receiving side counted.

Semantics (one fault at most per encoder frame, so every count is attributable):

* **silent** -- from ``silent_at_s`` (seconds after the emulator's first tick) for
  ``silent_for_s`` (0: for the rest of the run) the node transmits nothing at all (encoder, debug, status, flood). The plant keeps
  running, commands are still received, and the encoder alive counter keeps advancing as firmware
  would. ``SILENT`` counts the encoder frames that would have been sent (including delayed frames
  that fall due inside the window).
* **drop** -- a fraction of encoder frames is not sent; the alive counter was consumed, so the
  receiver sees a gap (``DROP`` == missing counters).
* **repeat** -- a fraction of encoder frames carries the counter of the last frame that went out
  valid instead of a fresh one (current data, valid CRC); the counter is not consumed, so the
  receiver sees exactly one ``REPEATED`` per injected repeat and no gap.
* **corrupt** -- a fraction of encoder frames has its CRC byte XORed with a non-zero mask, so it
  fails the CRC check for certain (``CORRUPT_CRC`` == ``BAD_CRC`` at the receiver).
* **delay** -- every encoder frame goes out ``delay_periods`` periods after it was produced (the
  transport latency of a slow gateway). ``DELAY`` counts frames sent late.
* **flood** -- frames with the unrelated id ``flood_id`` at ``flood_rate_hz`` (on average; the
  frames due in a period are sent in that period's tick). ``FLOOD`` counts frames handed to the bus.
* **ignore commands** -- the drive is deaf: received ``ForceCommand`` frames are drained and
  discarded, so the emulator's own command timeout applies u = 0. ``IGNORE_COMMANDS`` counts them.

Precedence per encoder frame: silent > drop > repeat > corrupt; delay applies to whatever is sent.
Each random fault has its own RNG stream derived from the seed, and every stream is drawn once per
frame whatever happens, so enabling one fault never changes the pattern of another and a run is
reproducible from ``seed``.
"""

from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass

import can

from otsm_rt.codec import ID_MASK, FaultKind
from otsm_rt.config import FaultConfig

#: What the injector decided for one encoder frame.
PASS = 0
DROP = 1
REPEAT = 2
CORRUPT = 3
SILENT = 4

_N_KINDS = max(int(k) for k in FaultKind) + 1


def _stream(seed: int | None, name: str) -> random.Random:
    """An independent, reproducible RNG per fault kind (``None`` seed: from the OS)."""
    if seed is None:
        return random.Random()
    return random.Random(f"otsm-plant-faults:{seed}:{name}")


@dataclass(frozen=True, slots=True)
class FaultPlan:
    """The faults in force, resolved from :class:`FaultConfig` and CLI flags, in periods."""

    drop_fraction: float = 0.0
    delay_periods: int = 0
    corrupt_crc_fraction: float = 0.0
    repeat_counter_fraction: float = 0.0
    silent_from_tick: int | None = None
    silent_until_tick: int | None = None
    flood_rate_hz: float = 0.0
    flood_id: int = FaultConfig.flood_id
    ignore_commands: bool = False

    @classmethod
    def from_config(cls, cfg: FaultConfig, period_s: float) -> FaultPlan:
        """Convert seconds to tick indices once, so the hot path only compares integers."""
        start = end = None
        if cfg.silent_at_s is not None:
            start = round(cfg.silent_at_s / period_s)
            # silent_for_s = 0: silent for the rest of the run (as config/plant.yaml documents)
            end = start + max(1, round(cfg.silent_for_s / period_s)) if cfg.silent_for_s > 0 \
                else None
        return cls(
            drop_fraction=float(cfg.drop_fraction),
            delay_periods=int(cfg.delay_periods),
            corrupt_crc_fraction=float(cfg.corrupt_crc_fraction),
            repeat_counter_fraction=float(cfg.repeat_counter_fraction),
            silent_from_tick=start,
            silent_until_tick=end,
            flood_rate_hz=float(cfg.flood_rate_hz),
            flood_id=int(cfg.flood_id),
            ignore_commands=bool(cfg.ignore_commands),
        )

    @property
    def active(self) -> bool:
        """True when any fault is configured (for the start-up log line and tools)."""
        return bool(
            self.drop_fraction > 0
            or self.delay_periods > 0
            or self.corrupt_crc_fraction > 0
            or self.repeat_counter_fraction > 0
            or self.silent_from_tick is not None
            or self.flood_rate_hz > 0
            or self.ignore_commands
        )


class FaultInjector:
    """Decides, per tick and per encoder frame, which fault (if any) to inject, and counts it.

    The emulator core asks :meth:`decide` for each encoder frame it produces, applies the
    decision (it owns the alive counter), passes what it would send through :meth:`delay`, and
    adds :meth:`flood` frames. It never touches the bus itself, so it is fully testable.
    """

    def __init__(self, plan: FaultPlan, period_s: float, seed: int | None = None) -> None:
        if period_s <= 0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.plan = plan
        self.period_s = period_s
        #: Injected faults by FaultKind (index = int(kind); index 0 unused).
        self.injected: list[int] = [0] * _N_KINDS
        self._rng_drop = _stream(seed, "drop")
        self._rng_repeat = _stream(seed, "repeat")
        self._rng_corrupt = _stream(seed, "corrupt")
        self._rng_flood = _stream(seed, "flood")
        self._delay: deque[tuple[int, can.Message]] = deque()
        self._flood_emitted = 0  # flood frames due so far (sent or suppressed by silence)

    # -- per tick -------------------------------------------------------------------------
    def is_silent(self, index: int) -> bool:
        """True while tick *index* lies in the silence window."""
        p = self.plan
        start = p.silent_from_tick
        if start is None or index < start:
            return False
        end = p.silent_until_tick
        return end is None or index < end

    def decide(self, index: int, can_repeat: bool) -> int:
        """Fault for the encoder frame of tick *index*: PASS, DROP, REPEAT, CORRUPT or SILENT.

        Every RNG stream is drawn exactly once per call, whatever is decided. A repeat needs a
        valid frame sent before (*can_repeat*), else the frame passes. A SILENT frame is counted
        here: it is never produced, not even into the delay line.
        """
        p = self.plan
        r_drop = self._rng_drop.random()
        r_repeat = self._rng_repeat.random()
        r_corrupt = self._rng_corrupt.random()
        if self.is_silent(index):
            self.injected[FaultKind.SILENT] += 1
            return SILENT
        if r_drop < p.drop_fraction:
            self.injected[FaultKind.DROP] += 1
            return DROP
        if can_repeat and r_repeat < p.repeat_counter_fraction:
            self.injected[FaultKind.REPEAT_COUNTER] += 1
            return REPEAT
        if r_corrupt < p.corrupt_crc_fraction:
            self.injected[FaultKind.CORRUPT_CRC] += 1
            return CORRUPT
        return PASS

    def corrupt(self, msg: can.Message) -> can.Message:
        """Break the CRC (byte 0) for certain: XOR with a seeded non-zero mask, in place."""
        msg.data[0] ^= self._rng_corrupt.randint(1, 255)
        return msg

    def delay(self, index: int, msg: can.Message | None, silent: bool, out: list) -> None:
        """Append to *out* the encoder frames due at tick *index* (after the configured delay).

        With no delay, *msg* goes straight to *out* unless the node is silent. Frames due inside
        the silence window are counted as SILENT and discarded; frames sent late count as DELAY.
        """
        n = self.plan.delay_periods
        if n <= 0:
            if msg is not None:
                if silent:
                    self.injected[FaultKind.SILENT] += 1
                else:
                    out.append(msg)
            return
        if msg is not None:
            self._delay.append((index + n, msg))
        q = self._delay
        while q and q[0][0] <= index:
            _, m = q.popleft()
            if silent:
                self.injected[FaultKind.SILENT] += 1
            else:
                self.injected[FaultKind.DELAY] += 1
                out.append(m)

    def flood(self, index: int, silent: bool, out: list) -> None:
        """Append the flood frames due by tick *index* (cumulative, so the average rate is exact)."""
        rate = self.plan.flood_rate_hz
        if rate <= 0:
            return
        # cumulative count of frames due by the end of this tick; the epsilon keeps an exact
        # product (1000 * 1e-3 * 1000.0) from flooring to one less
        due = math.floor((index + 1) * self.period_s * rate + 1e-9) - self._flood_emitted
        if due <= 0:
            return
        self._flood_emitted += due
        if silent:
            return
        fid = self.plan.flood_id
        ext = fid > ID_MASK
        rnd = self._rng_flood.getrandbits
        for _ in range(due):
            out.append(
                can.Message(
                    arbitration_id=fid,
                    is_extended_id=ext,
                    data=rnd(64).to_bytes(8, "little"),
                    dlc=8,
                )
            )
        self.injected[FaultKind.FLOOD] += due

    def ignore_command(self) -> None:
        """Count one command frame the deaf drive discarded."""
        self.injected[FaultKind.IGNORE_COMMANDS] += 1

    def counts(self) -> dict[str, int]:
        """Injected faults by kind name (lower case), every kind present."""
        return {k.name.lower(): self.injected[k] for k in FaultKind}
