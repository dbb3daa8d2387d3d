"""``otsm-trace convert IN OUT``: MCAP <-> any python-can log format, chosen by suffix.

To a log, the frames go through python-can's own writer for the suffix (``can.Logger``), with
their receive times. To MCAP, every frame goes through the recorder's write path
(:class:`~otsm_tools.trace.record.FrameRecorder`): ``/can/raw``, the decoded ``/axisN/...``
channels with derived fields and ``/can/rejected``, as ``otsm-trace record`` writes them, plus a
``converted`` metadata record (source, format, frames, timestamp resolution). A log holds no
configs: ``--config`` gives the derived fields their controller parameters, else the defaults.
Timestamps survive to 1 us (python-can's float seconds; see :mod:`otsm_tools.trace.source`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from otsm_tools.trace.frames import iter_raw
from otsm_tools.trace.mcap_io import TraceError, TraceWriter
from otsm_tools.trace.source import LOG_RESOLUTION_NS, LOG_SUFFIXES, log_suffix, open_trace


@dataclass
class ConvertResult:
    """How many frames went from ``source`` (format) to ``out`` (format)."""

    source: str
    out: str
    frames: int
    source_format: str
    out_format: str


def _channel_name(reader: Any) -> str:
    chan = (reader.metadata.get("recording") or {}).get("channel") or "can0"
    return "can0" if " " in chan or chan == "None" else chan


def convert(src: str | os.PathLike[str], dst: str | os.PathLike[str], *,
            configs: Sequence[Any] = (), progress: bool | None = None) -> ConvertResult:
    """Convert ``src`` to ``dst`` by their suffixes (``.mcap`` or a python-can log suffix)."""
    if os.path.abspath(src) == os.path.abspath(dst):
        raise TraceError(dst, "convert writes a new file: OUT must not be IN")
    out_log = log_suffix(dst)
    if out_log is None and Path(dst).suffix.lower() != ".mcap":
        raise ValueError(f"{dst}: unknown output format (suffix .mcap or one of "
                         f"{', '.join(LOG_SUFFIXES)}, optionally .gz)")
    reader = open_trace(src, progress=progress)
    src_fmt = getattr(reader, "format", "") or "mcap"
    n = 0
    if out_log is not None:
        import can

        chan = _channel_name(reader)
        try:
            writer = can.Logger(str(dst))
        except (OSError, ValueError) as exc:
            raise TraceError(dst, f"cannot create: {exc}") from exc
        try:
            for t_ns, msg in iter_raw(reader):
                msg.timestamp = t_ns / 1e9
                msg.channel = chan if out_log == ".log" else None
                writer.on_message_received(msg)
                n += 1
        finally:
            writer.stop()
        return ConvertResult(str(src), str(dst), n, src_fmt, out_log)
    from otsm_tools.trace.record import FrameRecorder, models_from_configs, write_config_metadata

    w = TraceWriter(dst)
    try:
        write_config_metadata(w, configs)
        rec = FrameRecorder(w, models_from_configs(configs), name="otsm-trace convert")
        for t_ns, msg in iter_raw(reader):
            rec.record(msg, t_ns)
            n += 1
        res = reader.status
        meta = {"from": str(src), "format": src_fmt, "frames": str(n),
                "complete": str(res.complete).lower(), "detail": res.detail}
        if src_fmt != "mcap":
            meta["timestamp_resolution_ns"] = str(LOG_RESOLUTION_NS)
        else:  # an MCAP to MCAP copy keeps the recorder's verdict and configs
            for name, d in reader.metadata.items():
                w.metadata(name, d)
        w.metadata("converted", meta)
        w.close()
    except BaseException:
        w.abort()
        raise
    return ConvertResult(str(src), str(dst), n, src_fmt, "mcap")


__all__ = ["ConvertResult", "convert"]
