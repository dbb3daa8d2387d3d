"""Frames in and out of a trace: the receive gate shared by recorder and report, raw <-> Message.

The gate judges a frame the way an otsm-rt receiver does: :func:`otsm_rt.codec.decode` for the
stateless checks (CRC, DLC, ids, ranges), then one :class:`otsm_rt.validate.RxValidator` per axis
(accepting every message type) for the alive-counter sequence (REPEATED, WRONG_SEQUENCE, lost
frames). Recorder and report use the same gate, so the trace's ``/can/rejected`` channel and
``otsm-trace report`` count the same frames for the same reasons as the controller would.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Iterator
from typing import Any

import can

from otsm_rt import codec
from otsm_rt.codec import DecodeError, MsgType, Reject
from otsm_rt.validate import RxValidator

NS = 1_000_000_000
ALL_TYPES = tuple(MsgType)

STAGE_DECODE = "decode"
STAGE_SEQUENCE = "sequence"
_SEQUENCE_REASONS = frozenset((Reject.REPEATED, Reject.WRONG_SEQUENCE))


class Gate:
    """Decode + per-axis sequence check. ``judge(msg) -> (frame | None, reason, detail, stage)``.

    ``frame`` is the decoded frame whenever the codec accepts it, *also* when the sequence
    check rejects it (``reason`` set, ``stage == "sequence"``): a trace shows what was on the
    bus and says what a receiver would have dropped.
    """

    def __init__(self, max_delta: int = 3) -> None:
        self.max_delta = max_delta
        self.validators: dict[int, RxValidator] = {}

    def validator(self, node: int) -> RxValidator:
        v = self.validators.get(node)
        if v is None:
            v = self.validators[node] = RxValidator(node, ALL_TYPES, self.max_delta)
        return v

    def judge(self, msg: can.Message) -> tuple[Any, Reject | None, str, str]:
        aid = msg.arbitration_id
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame or aid > 0x7FF:
            try:  # no axis to judge the sequence of: the codec alone says why it is refused
                return codec.decode(msg), None, "", ""
            except DecodeError as exc:
                return None, exc.reason, exc.detail, STAGE_DECODE
        v = self.validators.get(aid >> 5)
        if v is None:
            v = self.validator(aid >> 5)
        frame = v.check(msg)  # decodes once on the common path
        if frame is not None:
            return frame, None, "", ""
        reason = v.last_reason
        if reason in _SEQUENCE_REASONS:
            return codec.decode(msg), reason, v.last_detail, STAGE_SEQUENCE
        return None, reason, v.last_detail, STAGE_DECODE

    @property
    def lost_frames(self) -> int:
        return sum(v.lost_frames for v in self.validators.values())


def message_from_raw(d: dict[str, Any], t_ns: int) -> can.Message:
    """A ``/can/raw`` JSON record back to a ``can.Message`` (timestamp = receive time)."""
    data = base64.b64decode(d["data"])
    return can.Message(
        timestamp=t_ns / NS,
        arbitration_id=d["id"],
        is_extended_id=d["extended"],
        is_remote_frame=d["remote"],
        is_error_frame=d["error"],
        is_fd=d.get("fd", False),
        dlc=d["dlc"],
        data=data,
        check=False,
    )


def iter_raw(reader: Any) -> Iterator[tuple[int, can.Message]]:
    """``(receive time ns, can.Message)`` for every ``/can/raw`` record, in file order
    (a python-can log's frames as they are)."""
    frames = getattr(reader, "frames", None)
    if frames is not None:
        yield from frames()
        return

    from otsm_tools.trace.schemas import TOPIC_RAW

    loads = json.loads
    for m in reader.messages((TOPIC_RAW,)):
        yield m.log_time, message_from_raw(loads(m.data), m.log_time)


def recorded_sections(metadata: dict[str, dict[str, str]]) -> Iterator[tuple[str, dict, str]]:
    """(``"plant"`` | ``"controller"``, resolved config dict, source path) for every config the
    recorder stored in the trace's metadata (``config/...`` records; a scenario gives both
    sections), in metadata-name order. Unreadable records are skipped."""
    for name, rec in sorted(metadata.items()):
        if not name.startswith("config/"):
            continue
        try:
            resolved = json.loads(rec.get("resolved_json", "{}"))
        except ValueError:
            continue
        kind = rec.get("kind")
        if kind == "scenario":
            parts = [("plant", resolved.get("plant") or {}),
                     ("controller", resolved.get("controller") or {})]
        elif kind in ("plant", "controller"):
            parts = [(kind, resolved)]
        else:
            parts = []
        for section, d in parts:
            if d:
                yield section, d, rec.get("path", "")


def recorded_config(metadata: dict[str, dict[str, str]], section: str, node: int) -> Any:
    """The ``"controller"`` or ``"plant"`` config recorded for axis ``node``, validated (the
    first one that loads, in metadata-name order), else None."""
    from otsm_rt import config

    load = (config.controller_config_from_dict if section == "controller"
            else config.plant_config_from_dict)
    for sec, d, path in recorded_sections(metadata):
        if sec != section:
            continue
        try:
            cfg = load(d, path or None)
        except config.ConfigError:
            continue
        if cfg.node_id == node:
            return cfg
    return None
