"""RxValidator: the receive gate. A bad frame is counted by reason and dropped, never applied.

One validator per receiving process and axis. ``check(msg)`` returns the decoded frame, or None
after counting the rejection in ``counts[reason]``. On top of the stateless checks of
:func:`otsm_rt.codec.decode` it keeps, per message id, the E2E profile-2 alive-counter state
(delta = (counter - last) mod 16):

    first frame after construction / reset_sequence()   accepted (no reference yet)
    delta 1                                             accepted
    delta 0                                             REPEATED, rejected (reference kept)
    1 < delta <= max_delta                              accepted, lost_frames += delta - 1
    delta > max_delta                                   WRONG_SEQUENCE, rejected, and the
                                                        frame's counter becomes the reference

The last rule is the re-synchronisation: after a burst loss longer than max_delta frames the
first frame is rejected (we cannot tell how many were lost, 16 or 32 or ...), the next one is
judged against it and accepted if it follows. A sender with garbage counters keeps failing,
a sender that merely lost frames costs exactly one rejected frame. Rejected frames (bad CRC,
out of range...) never move the reference, so a corrupted frame shows up as one lost frame
when the next good one arrives. After a receive timeout, call ``reset_sequence()`` so the first
frame of the restarted stream is accepted as fresh.

Hot path: a dict lookup on the arbitration id, decode, an int compare. ``check`` never raises.
"""

from __future__ import annotations

from collections.abc import Iterable

import can

from .codec import (
    _DECODERS,
    NODE_MAX,
    DecodeError,
    Frame,
    MsgType,
    Reject,
    _decode,
    split_id,
    word_of,
)

__all__ = ["RxValidator"]

_FRESH = -1


class RxValidator:
    """Accept frames of *node_id* whose type is in *accept*; count every rejection by reason."""

    __slots__ = (
        "node_id",
        "accept",
        "max_delta",
        "counts",
        "total_rejected",
        "lost_frames",
        "accepted",
        "last_reason",
        "last_detail",
        "_last",
        "_ids",
    )

    def __init__(self, node_id: int, accept: Iterable[MsgType], max_delta: int = 3) -> None:
        if not (isinstance(node_id, int) and 0 <= node_id <= NODE_MAX):
            raise ValueError(f"node id {node_id!r} is not in 0..{NODE_MAX}")
        if not (isinstance(max_delta, int) and 1 <= max_delta <= 15):
            raise ValueError(f"max_delta {max_delta!r} is not in 1..15")
        types = tuple(dict.fromkeys(MsgType(t) for t in accept))
        if not types:
            raise ValueError("accept: no message types given")
        self.node_id = node_id
        self.accept: tuple[MsgType, ...] = types
        self.max_delta = max_delta
        self.counts: list[int] = [0] * (max(Reject) + 1)  # index = Reject value; [0] unused
        self.total_rejected = 0
        self.lost_frames = 0
        self.accepted = 0
        self.last_reason: Reject | None = None
        self.last_detail = ""
        self._ids: dict[MsgType, int] = {t: (node_id << 5) | t for t in types}
        # last accepted counter per accepted arbitration id; _FRESH = accept the next one
        self._last: dict[int, int] = dict.fromkeys(self._ids.values(), _FRESH)

    def check(self, msg: can.Message) -> Frame | None:
        """The decoded frame, or None if rejected (counted; ``last_reason``/``last_detail`` set)."""
        try:
            aid = msg.arbitration_id
            last = self._last.get(aid)
            if last is None or msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
                return self._not_ours(msg)
            frame = _decode(msg)
        except DecodeError as exc:
            return self._reject(exc.reason, exc.detail)
        except Exception as exc:  # never raise: a malformed object is a malformed frame
            return self._reject(Reject.WRONG_DLC, f"malformed frame object: {exc!r}")
        return frame if self._in_sequence(aid, frame.counter, last) else None

    def check_data(self, aid: int, data: bytes | bytearray | memoryview) -> Frame | None:
        """:meth:`check` for a classic 8-byte data frame under an accepted standard *aid*
        (the caller, the lean path, has checked that), from its bytes: the same verdicts."""
        try:
            w = word_of(data, aid)
            frame = _DECODERS[aid & 0x1F](w, data, aid)  # type: ignore[misc]
        except DecodeError as exc:
            return self._reject(exc.reason, exc.detail)
        return frame if self._in_sequence(aid, frame.counter, self._last[aid]) else None

    def check_word(self, aid: int, data: bytes | bytearray | memoryview) -> int:
        """:meth:`check_data` for a type whose fields cannot be out of range (Encoder): the
        checked 64-bit word, or -1 if rejected. No frame object (the lean hot path)."""
        try:
            w = word_of(data, aid)
        except DecodeError as exc:
            self._reject(exc.reason, exc.detail)
            return -1
        return w if self._in_sequence(aid, (w >> 8) & 0x0F, self._last[aid]) else -1

    def _in_sequence(self, aid: int, c: int, last: int) -> bool:
        """The alive-counter rule of the module docstring; counts a rejection."""
        if last != _FRESH:
            d = (c - last) & 0x0F
            if d != 1:
                if d == 0:
                    self._reject(Reject.REPEATED, f"id 0x{aid:03X}: counter {c} repeated")
                    return False
                if d > self.max_delta:
                    self._last[aid] = c  # re-sync: judge the next frame against this one
                    self._reject(
                        Reject.WRONG_SEQUENCE,
                        f"id 0x{aid:03X}: counter {c} after {last} (delta {d} > {self.max_delta})",
                    )
                    return False
                self.lost_frames += d - 1
        self._last[aid] = c
        self.accepted += 1
        return True

    def _not_ours(self, msg: can.Message) -> None:
        """Slow path: say why a frame that is not an accepted id of this node is dropped."""
        if msg.is_error_frame:
            return self._reject(Reject.ERROR_FRAME, f"error frame (id 0x{msg.arbitration_id:X})")
        aid = msg.arbitration_id
        if msg.is_extended_id:
            return self._reject(Reject.EXTENDED_ID, f"extended id 0x{aid:08X}")
        if msg.is_remote_frame and aid in self._last:
            return self._reject(Reject.REMOTE_FRAME, f"id 0x{aid:03X}: remote frame")
        try:
            node, t = split_id(aid)
        except ValueError:
            return self._reject(Reject.UNKNOWN_ID, f"id 0x{aid:X} is not an 11-bit id")
        if t is None:
            return self._reject(
                Reject.UNKNOWN_ID, f"id 0x{aid:03X}: message type 0x{aid & 0x1F:02X} is not defined"
            )
        if node != self.node_id:
            return self._reject(
                Reject.WRONG_NODE,
                f"id 0x{aid:03X}: {t.name} of node {node}, this is node {self.node_id}",
            )
        return self._reject(Reject.UNKNOWN_ID, f"id 0x{aid:03X}: {t.name} is not accepted here")

    def _reject(self, reason: Reject, detail: str) -> None:
        self.counts[reason] += 1
        self.total_rejected += 1
        self.last_reason = reason
        self.last_detail = detail
        return None

    def reset_sequence(self, msg_type: MsgType | None = None) -> None:
        """Forget the counter reference (all types, or one): the next frame is accepted as fresh."""
        if msg_type is None:
            for aid in self._last:
                self._last[aid] = _FRESH
            return
        t = MsgType(msg_type)
        if t not in self._ids:
            raise ValueError(f"{t.name} is not accepted by this validator")
        self._last[self._ids[t]] = _FRESH

    def counts_by_reason(self) -> dict[str, int]:
        """Non-zero counts keyed by reason name (for logs and status lines)."""
        return {r.name: self.counts[r] for r in Reject if self.counts[r]}

    def __repr__(self) -> str:
        return (
            f"RxValidator(node_id={self.node_id}, accept={[t.name for t in self.accept]}, "
            f"accepted={self.accepted}, rejected={self.total_rejected}, "
            f"lost={self.lost_frames})"
        )
