"""Live view: the recorder's channels over the Foxglove WebSocket protocol (``record --live``).

Built on the ``foxglove-sdk`` package (optional extra ``otsm-rt[live]``, imported only here, only
when ``--live`` is asked for). The tap sits on the writer side (:meth:`TraceWriter.attach_tap`):
every channel the trace gets is advertised with the same topic, JSON schema and metadata, and
every message written to the file is offered to a bounded queue that a publisher thread feeds
to the server. Offering never blocks: when the queue is full (a slow publisher) the message is
dropped from the live view and counted (``dropped``), never from the file; the receive loop is
not touched at all, and the publisher thread runs at the normal policy, below the recorder's
SCHED_FIFO threads. The SDK's server keeps a bounded backlog per client and drops the oldest
messages for a client that cannot keep up (its own count, not ours).
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import threading
import time
from typing import Any

DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"
DEFAULT_QUEUE = 50_000


class LiveUnavailable(RuntimeError):
    """``foxglove-sdk`` is not installed (``pip install 'otsm-rt[live]'``)."""


class LiveServer:
    """A Foxglove WebSocket server fed from the trace writer; see the module docstring."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *,
                 queue_max: int = DEFAULT_QUEUE, name: str = "otsm-trace") -> None:
        try:
            import foxglove
        except ImportError as exc:
            raise LiveUnavailable("--live needs the foxglove-sdk package: "
                                  "pip install 'otsm-rt[live]'") from exc
        self._fg = foxglove
        self._ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port,
                                                context=self._ctx)
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own error types
            raise OSError(f"cannot serve the live view on {host}:{port}: {exc}") from exc
        self.host = host
        self.port = int(self.server.port)
        self.queue_max = queue_max
        self._q: collections.deque[tuple[int, int, bytes]] = collections.deque()
        self._channels: dict[int, Any] = {}
        self.offered = 0
        self.sent = 0
        self.dropped = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="otsm-trace-live", daemon=True)
        self._thread.start()

    # -- the writer side: O(1), never blocks -------------------------------------------------

    def add_channel(self, cid: int, topic: str, schema_name: str, schema: dict[str, Any],
                    metadata: dict[str, str]) -> None:
        """Advertise a trace channel (same topic and JSON schema) to Foxglove clients."""
        fg = self._fg
        self._channels[cid] = fg.Channel(
            topic, message_encoding="json", context=self._ctx, metadata=dict(metadata),
            schema=fg.Schema(name=schema_name, encoding="jsonschema",
                             data=json.dumps(schema).encode()))

    def publish(self, cid: int, t_ns: int, data: bytes) -> None:
        """Offer one message; dropped (and counted) when the queue is full."""
        self.offered += 1
        if len(self._q) >= self.queue_max:
            self.dropped += 1
            return
        self._q.append((cid, t_ns, data))

    # -- the publisher thread ---------------------------------------------------------------

    def _run(self) -> None:
        # Under the recorder's SCHED_FIFO threads: the live view takes what CPU they leave.
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        q = self._q
        while not self._stop.is_set() or q:
            try:
                cid, t_ns, data = q.popleft()
            except IndexError:
                time.sleep(0.005)
                continue
            ch = self._channels.get(cid)
            if ch is not None:
                ch.log(data, log_time=t_ns)
                self.sent += 1

    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def summary(self) -> str:
        return (f"live view {self.url()}: {self.sent} messages published, {self.dropped} "
                f"dropped from the live view (never from the trace)")

    def close(self, timeout: float = 2.0) -> None:
        """Publish what is queued (at most ``timeout`` s), then stop the server."""
        self._stop.set()
        self._thread.join(timeout)
        self.server.stop()


__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "LiveServer", "LiveUnavailable"]
