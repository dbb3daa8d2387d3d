"""Is a trace complete? What the recorder says it lost, where, and what a killed recorder left.

Why one module: ``otsm-trace record`` writes the facts (the ``/recorder/loss`` channel, the
``recording_end`` metadata), and ``info``, ``report``, ``recover`` and the bench read them; the
one definition of "complete" lives here so they never disagree.

* ``/recorder/loss`` -- one message per loss the recorder noticed, stamped with the receive time
  of the first frame it kept *after* the loss (so the lost frames lie between the previous frame
  of the trace and this time): ``kind`` ``kernel`` (the socket buffer overflowed, counted by
  SO_RXQ_OVFL / SO_MEMINFO) or ``queue`` (the recorder's own queue was full), ``lost`` frames
  in this loss, ``total`` of that kind so far. A sequence gap on the wire that spans such a
  message is the recorder's, not a bus fault.
* ``recording_end`` -- written by a recorder that finished the file: its counters, ``lost``
  (every frame it knows it lost), ``complete`` (``true`` only when nothing was lost and the
  drain emptied the socket) and ``incomplete_why``.

A file without ``recording_end`` was not finished by its recorder (killed, disk full): it is
incomplete whatever it holds, and ``otsm-trace recover`` rewrites it into an indexed file.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

TOPIC_LOSS = "/recorder/loss"
LOSS_SCHEMA_NAME = "otsm.RecorderLoss"
LOSS_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": LOSS_SCHEMA_NAME,
    "description": "Frames the recorder lost just before this time (not a bus fault)",
    "type": "object",
    "properties": {
        "kind": {"type": "string", "enum": ["kernel", "queue"],
                 "description": "kernel: socket buffer overflow; queue: recorder queue full"},
        "lost": {"type": "integer", "minimum": 0, "description": "frames lost in this loss"},
        "total": {"type": "integer", "minimum": 0, "description": "lost of this kind so far"},
    },
    "required": ["kind", "lost", "total"],
    "additionalProperties": False,
}


@dataclass(frozen=True)
class RecordingState:
    """The recorder's verdict on one trace: ``complete``, frames ``lost`` (None: unknown) and
    why it is incomplete (one line, empty when complete)."""

    complete: bool
    lost: int | None
    why: str
    finished: bool  # the recorder wrote recording_end

    def label(self) -> str:
        """``complete`` or ``incomplete: ...`` for headers of info and report."""
        return "complete" if self.complete else f"incomplete: {self.why}"


def _int(v: Any) -> int | None:
    try:
        return int(str(v))
    except (TypeError, ValueError):
        return None


def recording_state(metadata: dict[str, dict[str, str]], truncated: bool = False
                    ) -> RecordingState:
    """The verdict from a trace's metadata (and whether the file was cut short)."""
    end = metadata.get("recording_end")
    recovered = metadata.get("recovered")
    if end is None:
        if recovered is not None:
            why = (f"recovered from a file its recorder did not finish ({recovered.get('from')}"
                   f": {recovered.get('detail') or 'no end record'}); frames after the last "
                   "complete chunk are lost")
        elif truncated:
            why = ("the recorder did not finish the file (killed?): frames after the last "
                   "complete chunk are lost; `otsm-trace recover` makes it an indexed file")
        else:
            why = "no recording_end record (not written by a finished otsm-trace record)"
        return RecordingState(False, None, why, False)
    lost = _int(end.get("lost"))
    if lost is None:  # traces of older recorders: the two counters only
        q = _int(end.get("dropped_queue")) or 0
        k = _int(end.get("dropped_kernel"))
        lost = q + (k or 0)
    flag = end.get("complete")
    complete = (flag == "true") if flag is not None else lost == 0
    why = end.get("incomplete_why") or (f"{lost} frames lost by the recorder" if lost else "")
    if not complete and not why:
        why = "the recorder marked it incomplete"
    if truncated and complete:
        complete, why = False, "the file is cut short after its end record"
    return RecordingState(complete, lost, why, True)


__all__ = ["LOSS_SCHEMA", "LOSS_SCHEMA_NAME", "TOPIC_LOSS", "RecordingState", "recording_state"]
