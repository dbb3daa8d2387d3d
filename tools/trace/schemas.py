"""Topics, jsonschemas and JSON conversion of the recorded channels.

Decoded channels are derived from the codec's frame dataclasses (``otsm_rt.codec.FRAME_TYPES``),
so a field added to the wire format shows up in the trace without touching this file. Every
numeric field is a flat top-level number (Foxglove's Plot panel plots ``/axis0/encoder.position``
directly); enum fields are stored as their integer *and* as ``<field>_name`` (flags as names
joined by ``|``) so the Raw Messages and State Transitions panels read well.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import math
import typing
from collections.abc import Callable
from enum import Enum, IntFlag
from typing import Any

from otsm_rt import codec
from otsm_rt.codec import MsgType

# ----------------------------------------------------------------------------------- topics

TOPIC_RAW = "/can/raw"
TOPIC_REJECTED = "/can/rejected"
TOPIC_LOG = "/log"

TOPIC_SUFFIX: dict[MsgType, str] = {
    MsgType.CONTROL: "control",
    MsgType.ENCODER: "encoder",
    MsgType.FORCE_COMMAND: "command",
    MsgType.SETPOINT: "setpoint",
    MsgType.CONTROLLER_STATUS: "controller_status",
    MsgType.CONTROLLER_REJECTS: "controller_rejects",
    MsgType.EMULATOR_STATUS: "emulator_status",
    MsgType.EMULATOR_DEBUG: "emulator_debug",
    MsgType.EMULATOR_FAULTS: "emulator_faults",
    MsgType.CONTROLLER_HEALTH: "controller_health",
}
SUFFIX_TYPE: dict[str, MsgType] = {v: k for k, v in TOPIC_SUFFIX.items()}


def decoded_topic(node_id: int, msg_type: MsgType) -> str:
    return f"/axis{node_id}/{TOPIC_SUFFIX[msg_type]}"


def parse_decoded_topic(topic: str) -> tuple[int, MsgType] | None:
    """``/axis3/encoder`` -> ``(3, MsgType.ENCODER)``; None for other topics."""
    if not topic.startswith("/axis"):
        return None
    head, _, suffix = topic[5:].partition("/")
    if not head.isdigit() or suffix not in SUFFIX_TYPE:
        return None
    return int(head), SUFFIX_TYPE[suffix]


# ----------------------------------------------------------------------------------- enums

def _regime_enum() -> type[Enum] | None:
    try:
        from otsm_rt.regime import Regime
    except ImportError:  # pragma: no cover - regime ships with otsm-rt
        return None
    return Regime


#: (message type, field) -> the enum whose names are stored next to the value.
ENUM_FIELDS: dict[tuple[MsgType, str], type[Enum]] = {
    (MsgType.CONTROL, "command"): codec.ControlCmd,
    (MsgType.CONTROL, "target"): codec.Target,
    (MsgType.CONTROLLER_STATUS, "state"): codec.State,
    (MsgType.CONTROLLER_STATUS, "faults"): codec.Fault,
    (MsgType.CONTROLLER_REJECTS, "reason"): codec.Reject,
    (MsgType.EMULATOR_STATUS, "state"): codec.EmuState,
    (MsgType.EMULATOR_STATUS, "flags"): getattr(codec, "EmuFlag", codec.Fault),
    (MsgType.EMULATOR_FAULTS, "kind"): codec.FaultKind,
    (MsgType.CONTROLLER_HEALTH, "feedback_link"): codec.LinkState,
    (MsgType.CONTROLLER_HEALTH, "host_link"): codec.LinkState,
}
_R = _regime_enum()
if _R is not None:
    ENUM_FIELDS[(MsgType.CONTROLLER_STATUS, "regime")] = _R


def enum_name(enum: type[Enum], value: int) -> str:
    """Name of ``value`` in ``enum``; flags as ``A|B`` ("" for none); unknown values as digits."""
    try:
        name = enum(value).name  # type: ignore[call-arg]
    except ValueError:
        return str(int(value))
    if name is None:  # a flag value with no name (0, or undefined bits)
        if issubclass(enum, IntFlag) and value:
            return str(int(value))
        return ""
    return name


# ----------------------------------------------------------------------------------- schemas

_JSON_TYPES = {float: "number", int: "integer", bool: "boolean"}


@dataclasses.dataclass(frozen=True)
class FieldSpec:
    name: str
    json_type: str
    enum: type[Enum] | None


def _frame_fields(msg_type: MsgType) -> tuple[FieldSpec, ...]:
    cls = codec.FRAME_TYPES[msg_type]
    hints = typing.get_type_hints(cls, vars(codec))
    out = []
    for f in dataclasses.fields(cls):
        enum = ENUM_FIELDS.get((msg_type, f.name))
        hint = hints.get(f.name, int)
        if enum is not None:
            jt = "integer"
        elif isinstance(hint, type) and issubclass(hint, Enum):
            enum, jt = hint, "integer"
        else:
            jt = _JSON_TYPES.get(hint, "number")
        out.append(FieldSpec(f.name, jt, enum))
    return tuple(out)


FRAME_FIELDS: dict[MsgType, tuple[FieldSpec, ...]] = {t: _frame_fields(t) for t in TOPIC_SUFFIX}

#: Derived fields per type: name -> (json type, description). Optional (absent when unknown).
DERIVED: dict[MsgType, dict[str, tuple[str, str]]] = {
    MsgType.ENCODER: {
        "x1": ("number", "position error x - x_ref(t): the set point followed as a ramp while ACTIVE (otsm_rt.reference)"),
        "x2": ("number", "velocity error v - v_ref"),
        "s": ("number", "sliding variable of the configured law at (x1, x2)"),
        "period_us": ("number", "receive time since the previous Encoder frame of this axis"),
    },
    MsgType.FORCE_COMMAND: {
        "latency_us": (
            "number",
            "receive time minus that of the latest Encoder frame whose counter it answers",
        ),
        "s": ("number", "sliding variable at the answered Encoder frame"),
        "regime": ("integer", "live regime estimate (otsm_rt.regime.RegimeTracker) from (s, u)"),
        "regime_name": ("string", "name of regime"),
    },
}


def frame_schema(msg_type: MsgType) -> dict[str, Any]:
    """jsonschema (draft 2020-12) of the decoded channel of ``msg_type``."""
    cls = codec.FRAME_TYPES[msg_type]
    props: dict[str, Any] = {
        "node": {"type": "integer", "minimum": 0, "maximum": 63, "description": "axis node id"},
    }
    required = ["node"]
    for fs in FRAME_FIELDS[msg_type]:
        props[fs.name] = {"type": fs.json_type}
        required.append(fs.name)
        if fs.enum is not None:
            props[f"{fs.name}_name"] = {
                "type": "string",
                "description": f"{fs.name} as {fs.enum.__name__} name(s)",
            }
            required.append(f"{fs.name}_name")
    for name, (jt, desc) in DERIVED.get(msg_type, {}).items():
        props[name] = {"type": jt, "description": f"derived: {desc}"}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"otsm.{cls.__name__}",
        "description": (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else "",
        "type": "object",
        "properties": props,
        "required": required,
        "additionalProperties": False,
    }


def frame_schema_name(msg_type: MsgType) -> str:
    return f"otsm.{codec.FRAME_TYPES[msg_type].__name__}"


RAW_SCHEMA_NAME = "otsm.CanFrame"
RAW_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": RAW_SCHEMA_NAME,
    "description": "Every frame received on the bus, as received",
    "type": "object",
    "properties": {
        "id": {"type": "integer", "minimum": 0, "description": "arbitration id"},
        "extended": {"type": "boolean"},
        "remote": {"type": "boolean"},
        "error": {"type": "boolean", "description": "SocketCAN error frame (id = error class)"},
        "fd": {"type": "boolean"},
        "dlc": {"type": "integer", "minimum": 0, "maximum": 15},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
    "required": ["id", "extended", "remote", "error", "fd", "dlc", "data"],
    "additionalProperties": False,
}

REJECTED_SCHEMA_NAME = "otsm.RejectedFrame"
REJECTED_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": REJECTED_SCHEMA_NAME,
    "description": "A frame a receiver would drop, and why (otsm_rt.codec.Reject)",
    "type": "object",
    "properties": {
        "id": {"type": "integer", "minimum": 0},
        "extended": {"type": "boolean"},
        "remote": {"type": "boolean"},
        "error": {"type": "boolean"},
        "dlc": {"type": "integer", "minimum": 0, "maximum": 15},
        "data": {"type": "string", "contentEncoding": "base64"},
        "reason": {"type": "integer", "description": "otsm_rt.codec.Reject value"},
        "reason_name": {"type": "string"},
        "detail": {"type": "string"},
        "stage": {
            "type": "string",
            "enum": ["decode", "sequence"],
            "description": "decode: the codec refused it (not in the decoded channels); "
            "sequence: decoded, but a receiver drops it (alive counter repeated/out of order)",
        },
    },
    "required": ["id", "extended", "remote", "error", "dlc", "data", "reason", "reason_name",
                 "detail", "stage"],
    "additionalProperties": False,
}

LOG_SCHEMA_NAME = "foxglove.Log"
#: Foxglove's foxglove.Log, JSON flavour (https://docs.foxglove.dev/docs/visualization/message-schemas/log)
LOG_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
            "required": ["sec", "nsec"],
            "description": "Timestamp of log message",
        },
        "level": {
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [
                {"title": "UNKNOWN", "const": 0},
                {"title": "DEBUG", "const": 1},
                {"title": "INFO", "const": 2},
                {"title": "WARNING", "const": 3},
                {"title": "ERROR", "const": 4},
                {"title": "FATAL", "const": 5},
            ],
        },
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}

LOG_DEBUG, LOG_INFO, LOG_WARNING, LOG_ERROR, LOG_FATAL = 1, 2, 3, 4, 5


# ----------------------------------------------------------------------------------- JSON

_encoder = json.JSONEncoder(separators=(",", ":"), allow_nan=False)
_encode = _encoder.encode


def dumps(obj: dict[str, Any]) -> bytes:
    """Compact JSON; a non-finite float becomes null (NaN is not JSON, Foxglove would choke)."""
    try:
        return _encode(obj).encode()
    except ValueError:
        clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                 for k, v in obj.items()}
        return _encode(clean).encode()


_b64 = base64.b64encode


def raw_dict(msg: Any) -> dict[str, Any]:
    return {
        "id": msg.arbitration_id,
        "extended": bool(msg.is_extended_id),
        "remote": bool(msg.is_remote_frame),
        "error": bool(msg.is_error_frame),
        "fd": bool(msg.is_fd),
        "dlc": msg.dlc,
        "data": _b64(bytes(msg.data)).decode(),
    }


def rejected_dict(msg: Any, reason: int, reason_name: str, detail: str, stage: str
                  ) -> dict[str, Any]:
    return {
        "id": msg.arbitration_id,
        "extended": bool(msg.is_extended_id),
        "remote": bool(msg.is_remote_frame),
        "error": bool(msg.is_error_frame),
        "dlc": msg.dlc,
        "data": _b64(bytes(msg.data)).decode(),
        "reason": int(reason),
        "reason_name": reason_name,
        "detail": detail,
        "stage": stage,
    }


def _make_converter(msg_type: MsgType) -> Callable[[Any, int], dict[str, Any]]:
    specs = FRAME_FIELDS[msg_type]
    plain = [(fs.name, fs.json_type) for fs in specs if fs.enum is None]
    enums = [(fs.name, fs.enum) for fs in specs if fs.enum is not None]
    cache: dict[tuple[str, int], str] = {}

    def convert(frame: Any, node: int) -> dict[str, Any]:
        d: dict[str, Any] = {"node": node}
        for name, jt in plain:
            v = getattr(frame, name)
            d[name] = bool(v) if jt == "boolean" else (float(v) if jt == "number" else int(v))
        for name, enum in enums:
            v = int(getattr(frame, name))
            d[name] = v
            key = (name, v)
            label = cache.get(key)
            if label is None:
                label = cache[key] = enum_name(enum, v)  # type: ignore[arg-type]
            d[f"{name}_name"] = label
        return d

    return convert


CONVERTERS: dict[MsgType, Callable[[Any, int], dict[str, Any]]] = {
    t: _make_converter(t) for t in TOPIC_SUFFIX
}


def log_dict(t_ns: int, level: int, message: str, name: str, file: str = "", line: int = 0
             ) -> dict[str, Any]:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return {"timestamp": {"sec": sec, "nsec": nsec}, "level": level, "message": message,
            "name": name, "file": file, "line": line}
