"""One way in for every trace reader: an MCAP file, or a python-can log file behind the same face.

``report``, ``info``, ``plot``, ``export``, ``replay`` and ``convert`` open a trace with
:func:`open_trace`. An MCAP file gives a :class:`~otsm_tools.trace.mcap_io.TraceReader`; a log
in any format python-can reads (``.log`` candump -L, ``.asc``, ``.blf``, ``.trc``, ``.csv``,
also ``.gz``-compressed) gives a :class:`LogTrace`, read through ``can.LogReader`` (python-can's
parsers, not ours). A :class:`LogTrace` offers what the tools use of a ``TraceReader``: its
frames as ``/can/raw`` messages with receive times in ns, a ``status``, ``channels`` and
``metadata`` -- empty, because a log holds no configs and no recorder-loss channel: the tools
then use the shipped defaults (or ``--config``) and call the trace's completeness unknown.

Timestamps: python-can hands out float seconds, whose resolution at today's epoch is about
0.24 us; every log time is rounded to the microsecond (the resolution of candump, ASC and TRC;
BLF stores ns or 10 us, CSV a float), so ns -> log -> ns keeps a time to 1 us.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from otsm_tools.trace.mcap_io import (
    MCAP_MAGIC,
    ChannelInfo,
    ReadStatus,
    TraceError,
    TraceMessage,
    TraceReader,
)
from otsm_tools.trace.schemas import RAW_SCHEMA_NAME, TOPIC_RAW, dumps, raw_dict

#: Suffixes read and written through python-can (``.gz`` may follow any of them).
LOG_SUFFIXES = (".log", ".asc", ".blf", ".trc", ".csv")
#: Resolution every log timestamp is rounded to (ns).
LOG_RESOLUTION_NS = 1000


def log_suffix(path: str | os.PathLike[str]) -> str | None:
    """The python-can format suffix of ``path`` (``.asc`` for ``x.asc.gz``), else None."""
    suffixes = [s.lower() for s in Path(path).suffixes]
    if suffixes and suffixes[-1] == ".gz":
        suffixes = suffixes[:-1]
    if suffixes and suffixes[-1] in LOG_SUFFIXES:
        return suffixes[-1]
    return None


def log_time_ns(timestamp: float) -> int:
    """A python-can float timestamp (s) as ns, rounded to :data:`LOG_RESOLUTION_NS`."""
    return int(round(timestamp * 1e6)) * LOG_RESOLUTION_NS


def is_mcap(path: str | os.PathLike[str]) -> bool:
    """Whether the file starts with the MCAP magic (False for a missing or short file)."""
    try:
        with open(path, "rb") as f:
            return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:
        return False


class LogTrace:
    """A python-can log file as a trace: raw frames only, no metadata, completeness unknown."""

    is_log = True

    def __init__(self, path: str | os.PathLike[str], *, progress: bool | None = None,
                 warn: Callable[[str], None] | None = None) -> None:
        self.path = Path(path)
        self.progress = progress
        self.warn = warn
        self.status = ReadStatus()
        self.metadata: dict[str, dict[str, str]] = {}
        self.channels: dict[int, ChannelInfo] = {}
        self.format = log_suffix(path) or ""
        if not self.path.exists():
            raise TraceError(self.path, "no such file")
        if self.path.is_dir():
            raise TraceError(self.path, "is a directory, not a trace file")

    def frames(self) -> Iterator[tuple[int, Any]]:
        """``(receive time ns, can.Message)`` for every frame, in file order."""
        import can

        st = self.status = ReadStatus(file_bytes=self.path.stat().st_size, library="python-can")
        ch = ChannelInfo(0, TOPIC_RAW, "json", RAW_SCHEMA_NAME, b"", {})
        self.channels = {0: ch}
        try:
            # ASC: absolute times (the header's date + offsets), not offsets from the start
            kwargs = {"relative_timestamp": False} if self.format == ".asc" else {}
            reader = can.LogReader(str(self.path), **kwargs)
        except Exception as exc:  # noqa: BLE001 - python-can's parsers raise their own types
            raise TraceError(self.path, f"cannot read as a python-can log: {exc}") from exc
        try:
            for msg in reader:
                t_ns = log_time_ns(msg.timestamp)
                ch.count += 1
                if ch.first_ns is None:
                    ch.first_ns = t_ns
                ch.last_ns = t_ns
                yield t_ns, msg
        except Exception as exc:  # noqa: BLE001 - python-can's parsers raise their own types
            raise TraceError(self.path, f"not a readable {self.format} log (python-can: "
                             f"{type(exc).__name__}: {exc}) after {ch.count} frames") from exc
        finally:
            stop = getattr(reader, "stop", None)
            if stop is not None:
                stop()
        st.complete = True
        st.good_bytes = st.file_bytes

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[TraceMessage]:
        """The frames as ``/can/raw`` messages (the only topic a log has)."""
        wanted = set(topics) if topics is not None else None
        give = wanted is None or TOPIC_RAW in wanted
        for t_ns, msg in self.frames():
            if give:
                yield TraceMessage(TOPIC_RAW, t_ns, dumps(raw_dict(msg)), RAW_SCHEMA_NAME, 0)

    def scan(self) -> ReadStatus:
        for _ in self.frames():
            pass
        return self.status


def open_trace(path: str | os.PathLike[str], *, progress: bool | None = None,
               warn: Callable[[str], None] | None = None) -> TraceReader | LogTrace:
    """A reader for ``path``: MCAP by its magic, else a python-can log by its suffix."""
    if log_suffix(path) is not None and not is_mcap(path):
        return LogTrace(path, progress=progress, warn=warn)
    return TraceReader(path, progress=progress, warn=warn)


def trace_recording_state(reader: Any) -> Any:
    """The recorder's verdict for ``reader``; for a log: not complete, losses unknown."""
    from otsm_tools.trace.integrity import RecordingState, recording_state

    if getattr(reader, "is_log", False):
        return RecordingState(False, None, "unknown: a python-can log has no record of what "
                              "its recorder lost", False)
    return recording_state(reader.metadata, reader.status.truncated)


NO_METADATA_NOTE = ("a python-can log holds no configs: the shipped defaults (or --config) "
                    "are used, and no recorder-loss channel: its completeness is unknown")

__all__ = ["LOG_RESOLUTION_NS", "LOG_SUFFIXES", "NO_METADATA_NOTE", "LogTrace", "is_mcap",
           "log_suffix", "log_time_ns", "open_trace", "trace_recording_state"]
