"""Structured one-line logging: ``event=feedback_timeout axis=0 periods=3``.

Why one line per event: journald, grep and log shippers all work per line, and a logfmt line is
both human-readable and machine-parsable. Under systemd (``JOURNAL_STREAM`` or ``INVOCATION_ID``
set) lines carry no timestamp -- journald stamps them itself -- and start with the sd-daemon
``<N>`` syslog-priority prefix so ``journalctl -p warning`` works. Elsewhere each line starts with
an ISO-8601 UTC timestamp and the level name.

Never log per control cycle: :func:`event` formats only when the level is enabled, but the
daemon loop should still only log on state changes.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
from collections.abc import Mapping
from typing import IO, Any

__all__ = [
    "JournaldFormatter",
    "PlainFormatter",
    "configure",
    "event",
    "format_fields",
    "format_value",
    "get_logger",
    "parse_fields",
    "parse_level",
    "under_systemd",
]

# logging level -> syslog priority (sd-daemon(3): <3> err, <4> warning, <6> info, <7> debug).
_SYSLOG_PRIORITY = (
    (logging.CRITICAL, 2),
    (logging.ERROR, 3),
    (logging.WARNING, 4),
    (logging.INFO, 6),
)

_LEVEL_NAMES = {
    "critical": logging.CRITICAL,
    "error": logging.ERROR,
    "warning": logging.WARNING,
    "warn": logging.WARNING,
    "info": logging.INFO,
    "debug": logging.DEBUG,
}

_handler: logging.Handler | None = None


def syslog_priority(levelno: int) -> int:
    """Map a :mod:`logging` level number to a syslog priority (0 emerg .. 7 debug)."""
    for threshold, prio in _SYSLOG_PRIORITY:
        if levelno >= threshold:
            return prio
    return 7


def parse_level(level: int | str) -> int:
    """``"info"``/``"WARNING"``/``20`` -> a logging level; a clear ValueError otherwise."""
    if isinstance(level, bool):
        raise ValueError(f"log level must be a name or a number, not {level!r}")
    if isinstance(level, int):
        return level
    try:
        return _LEVEL_NAMES[str(level).strip().lower()]
    except KeyError:
        names = ", ".join(sorted(_LEVEL_NAMES))
        raise ValueError(f"unknown log level {level!r} (expected one of: {names})") from None


def under_systemd(env: Mapping[str, str] | None = None) -> bool:
    """True when started by systemd: its stdout/stderr go to journald, which adds timestamps."""
    env = os.environ if env is None else env
    return bool(env.get("JOURNAL_STREAM") or env.get("INVOCATION_ID"))


def _needs_quotes(s: str) -> bool:
    if not s:
        return True
    for ch in s:
        if ch in ' ="\\' or ord(ch) < 0x20 or ch == "\x7f":
            return True
    return False


def _quote(s: str) -> str:
    out = s.replace("\\", "\\\\").replace('"', '\\"')
    out = out.replace("\n", "\\n").replace("\r", "\\r").replace("\t", "\\t")
    if any(ord(c) < 0x20 or c == "\x7f" for c in out):
        out = "".join(c if ord(c) >= 0x20 and c != "\x7f" else f"\\x{ord(c):02x}" for c in out)
    return f'"{out}"'


def format_value(value: Any) -> str:
    """One logfmt value: bare when safe, else double-quoted with backslash escapes.

    bool -> ``true``/``false``, None -> ``null``, floats in shortest round-trip form
    (``nan``/``inf`` spelled out), sequences as comma-joined items, anything else via ``str``.
    """
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, (list, tuple, set, frozenset)):
        items = sorted(value) if isinstance(value, (set, frozenset)) else value
        text = ",".join(format_value(v).strip('"') for v in items)
    else:
        text = str(value)
    return _quote(text) if _needs_quotes(text) else text


def _format_key(key: str) -> str:
    clean = "".join(c if (c.isalnum() or c in "_.-") else "_" for c in str(key))
    return clean or "_"


def format_fields(name: str | None = None, /, **fields: Any) -> str:
    """``event=name k=v ...`` in argument order (no timestamp, no level)."""
    parts = [f"event={format_value(name)}"] if name is not None else []
    parts.extend(f"{_format_key(k)}={format_value(v)}" for k, v in fields.items())
    return " ".join(parts)


def event(log: logging.Logger | logging.LoggerAdapter, name: str, /, *,
          level: int | str = logging.INFO, **fields: Any) -> None:
    """Log one structured event line, e.g. ``event(log, "feedback_timeout", axis=0, periods=3)``.

    ``level`` picks the severity (``logging.WARNING`` or ``"warning"``); the line is only built
    when that level is enabled, so a disabled debug event costs one method call.
    """
    levelno = parse_level(level)
    if not log.isEnabledFor(levelno):
        return
    log.log(levelno, "%s", format_fields(name, **fields))


def _exc_lines(formatter: logging.Formatter, record: logging.LogRecord) -> list[str]:
    extra: list[str] = []
    if record.exc_info:
        if not record.exc_text:
            record.exc_text = formatter.formatException(record.exc_info)
    if record.exc_text:
        extra.extend(record.exc_text.splitlines())
    if record.stack_info:
        extra.extend(formatter.formatStack(record.stack_info).splitlines())
    return extra


class JournaldFormatter(logging.Formatter):
    """``<4>otsm.rt: event=...``: sd-daemon priority prefix, no timestamp.

    A traceback spans several lines; each gets the prefix so journald keeps the priority.
    """

    def format(self, record: logging.LogRecord) -> str:
        prefix = f"<{syslog_priority(record.levelno)}>"
        head = f"{prefix}{record.name}: {record.getMessage()}"
        extra = _exc_lines(self, record)
        if not extra:
            return head
        return "\n".join([head, *(prefix + line for line in extra)])


class PlainFormatter(logging.Formatter):
    """``2025-01-31T12:00:00.123Z WARNING otsm.rt: event=...`` for terminals and files."""

    def format(self, record: logging.LogRecord) -> str:
        t = time.gmtime(record.created)
        ms = int(record.msecs)
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", t) + f".{ms:03d}Z"
        head = f"{stamp} {record.levelname} {record.name}: {record.getMessage()}"
        extra = _exc_lines(self, record)
        return "\n".join([head, *extra]) if extra else head


def configure(level: int | str = "info", journald: bool | None = None,
              stream: IO[str] | None = None) -> logging.Handler:
    """Install the one-line handler on the root logger (idempotent; replaces our last handler).

    ``journald=None`` detects systemd via :func:`under_systemd`. Output goes to ``stream``
    (default stderr, which systemd connects to the journal).
    """
    global _handler
    levelno = parse_level(level)
    if journald is None:
        journald = under_systemd()
    handler = logging.StreamHandler(stream if stream is not None else sys.stderr)
    handler.setFormatter(JournaldFormatter() if journald else PlainFormatter())
    root = logging.getLogger()
    if _handler is not None:
        root.removeHandler(_handler)
    root.addHandler(handler)
    root.setLevel(levelno)
    _handler = handler
    return handler


def get_logger(name: str) -> logging.Logger:
    """The logger for ``name`` (pass ``__name__``); :func:`configure` formats all of them."""
    return logging.getLogger(name)


def parse_fields(line: str) -> dict[str, str]:
    r"""Parse one ``key=value key="quoted value"`` line as this module writes it.

    The inverse of :func:`format_fields` for its string output (tools read the daemons'
    ``event=stats`` lines with it): a bare value runs to
    the next space; a quoted one undoes ``\\``, ``\"``, ``\n``, ``\r``, ``\t`` and
    ``\xNN``. Words without ``=`` (timestamp, level, logger name) are skipped. Not shlex: an
    apostrophe in a bare value (``error=can't``) must not swallow the rest of the line.
    """
    out: dict[str, str] = {}
    i, n = 0, len(line)
    while i < n:
        while i < n and line[i] == " ":
            i += 1
        j = i
        while j < n and line[j] not in " =":
            j += 1
        key = line[i:j]
        if j >= n or line[j] != "=":
            i = j
            continue
        j += 1
        if j < n and line[j] == '"':
            buf: list[str] = []
            j += 1
            while j < n and line[j] != '"':
                c = line[j]
                if c == "\\" and j + 1 < n:
                    e = line[j + 1]
                    if e == "x" and _is_hex(line[j + 2 : j + 4]):
                        buf.append(chr(int(line[j + 2 : j + 4], 16)))
                        j += 4
                        continue
                    buf.append(_UNESCAPE.get(e, e))
                    j += 2
                    continue
                buf.append(c)
                j += 1
            value = "".join(buf)
            j += 1  # the closing quote
        else:
            k = j
            while k < n and line[k] != " ":
                k += 1
            value = line[j:k]
            j = k
        if key:
            out[key] = value
        i = j
    return out


_UNESCAPE = {"n": "\n", "r": "\r", "t": "\t"}


def _is_hex(text: str) -> bool:
    return len(text) == 2 and all(c in "0123456789abcdefABCDEF" for c in text)
