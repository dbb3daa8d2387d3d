"""Dependency-free ``sd_notify``: READY=1, WATCHDOG=1, STATUS=..., STOPPING=1, MAINPID=...

Why not libsystemd/python-systemd: the protocol is one AF_UNIX datagram, and the daemon must
not grow a C dependency for it. Why it never raises: :meth:`Notifier.watchdog` runs inside
the real-time loop, where a missing or full notify socket must cost a counter increment, not
an exception (systemd's watchdog will notice the silence on its own).

With ``NOTIFY_SOCKET`` unset (not started by systemd with ``Type=notify``) every call is a
cheap no-op returning False.
"""

from __future__ import annotations

import errno
import os
import socket
from collections.abc import Mapping

__all__ = ["Notifier", "parse_watchdog"]

# sun_path is 108 bytes on Linux, including the terminating NUL for filesystem paths.
_SUN_PATH_MAX = 108


def parse_watchdog(env: Mapping[str, str], pid: int) -> tuple[int | None, str | None]:
    """``(WATCHDOG_USEC, why_not)`` for this pid, as sd_watchdog_enabled(3) decides.

    The watchdog applies only when WATCHDOG_USEC is a positive integer and WATCHDOG_PID is
    unset or names this process (a child that inherited the environment must not ping).
    """
    raw = env.get("WATCHDOG_USEC")
    if raw is None or raw == "":
        return None, "WATCHDOG_USEC is not set (no WatchdogSec= in the unit)"
    try:
        usec = int(raw)
    except ValueError:
        return None, f"WATCHDOG_USEC={raw!r} is not an integer"
    if usec <= 0:
        return None, f"WATCHDOG_USEC={raw!r} is not positive"
    wpid = env.get("WATCHDOG_PID")
    if wpid:
        try:
            target = int(wpid)
        except ValueError:
            return None, f"WATCHDOG_PID={wpid!r} is not an integer"
        if target != pid:
            return None, f"WATCHDOG_PID={target} is another process (this is {pid})"
    return usec, None


class Notifier:
    """sd_notify sender bound to ``NOTIFY_SOCKET`` (a path, or ``@name`` for abstract sockets).

    Attributes: ``enabled`` (a usable socket address was given), ``address`` (as given),
    ``watchdog_usec`` and ``watchdog_interval_s`` (half of WATCHDOG_USEC: the ping period
    systemd recommends; None when the watchdog is off for this process), ``sent``, ``failed``,
    ``last_error`` and ``disabled_reason``/``watchdog_reason`` for the startup log.

    ``unset_environment=True`` removes NOTIFY_SOCKET/WATCHDOG_* from ``os.environ`` after
    reading them, so child processes do not talk to systemd on our behalf.
    """

    __slots__ = ("enabled", "address", "disabled_reason", "watchdog_usec", "watchdog_interval_s",
                 "watchdog_reason", "sent", "failed", "last_error", "_sock", "_sockaddr", "_interval_ns",
                 "_next_ping_ns", "_pid")

    _READY = b"READY=1"
    _WATCHDOG = b"WATCHDOG=1"
    _STOPPING = b"STOPPING=1"

    def __init__(self, env: Mapping[str, str] | None = None, *,
                 unset_environment: bool = False) -> None:
        env = os.environ if env is None else env
        self._pid = os.getpid()
        self.sent = 0
        self.failed = 0
        self.last_error: str | None = None
        self._sock: socket.socket | None = None
        raw = env.get("NOTIFY_SOCKET") or ""
        self._sockaddr, self.disabled_reason = self._parse_address(raw)
        self.enabled = self._sockaddr is not None
        # As given (a path or "@name"), for logs; the socket address itself is _sockaddr.
        self.address: str | None = raw if self.enabled else None
        usec, why = parse_watchdog(env, self._pid)
        self.watchdog_usec = usec
        self.watchdog_reason = why
        self.watchdog_interval_s = usec / 2e6 if usec is not None else None
        self._interval_ns = usec * 500 if usec is not None else 0  # half, in ns
        self._next_ping_ns = 0
        if self.enabled:
            try:
                self._sock = socket.socket(socket.AF_UNIX,
                                           socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            except OSError as exc:
                self.enabled = False
                self.disabled_reason = f"cannot create AF_UNIX datagram socket: {exc}"
                self._sock = None
        if unset_environment:
            for key in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                os.environ.pop(key, None)

    @staticmethod
    def _parse_address(raw: str) -> tuple[str | bytes | None, str | None]:
        if not raw:
            return None, "NOTIFY_SOCKET is not set (not started by systemd with Type=notify)"
        if raw.startswith("@"):
            name = b"\0" + raw[1:].encode()
            if len(name) > _SUN_PATH_MAX:
                return None, f"NOTIFY_SOCKET abstract name is longer than {_SUN_PATH_MAX} bytes"
            return name, None
        if raw.startswith("/"):
            if len(raw.encode()) >= _SUN_PATH_MAX:
                return None, f"NOTIFY_SOCKET path is longer than {_SUN_PATH_MAX - 1} bytes"
            return raw, None
        return None, (f"NOTIFY_SOCKET={raw!r} is neither an absolute path nor an @abstract "
                      "name (vsock: addresses are not supported)")

    @property
    def watchdog_enabled(self) -> bool:
        return self.enabled and self.watchdog_usec is not None

    def _send(self, payload: bytes) -> bool:
        sock = self._sock
        if sock is None:
            return False
        try:
            sock.sendto(payload, self._sockaddr)
        except OSError as exc:
            self.failed += 1
            name = errno.errorcode.get(exc.errno or 0, "")
            self.last_error = f"{name or 'error'}: {exc.strerror or exc}"
            return False
        self.sent += 1
        return True

    def notify(self, *assignments: str) -> bool:
        """Send raw ``KEY=value`` assignments in one datagram. False when disabled or failed."""
        if self._sock is None:
            return False
        return self._send("\n".join(assignments).encode("utf-8", "replace"))

    @staticmethod
    def _status_line(text: str) -> str:
        # A newline would start a new assignment and let the text inject e.g. READY=1.
        return "STATUS=" + " ".join(str(text).splitlines())

    def ready(self, status: str | None = None) -> bool:
        """READY=1 (optionally with a STATUS line): start-up is complete."""
        if self._sock is None:
            return False
        if status is None:
            return self._send(self._READY)
        return self.notify("READY=1", self._status_line(status))

    def watchdog(self) -> bool:
        """WATCHDOG=1. Pre-encoded and non-blocking: cheap enough for the RT loop."""
        if self._sock is None:
            return False
        return self._send(self._WATCHDOG)

    def watchdog_if_due(self, now_ns: int) -> bool:
        """Ping when half the watchdog interval has passed since the last ping (else no-op).

        One integer compare per call when nothing is due, so the loop can call it every cycle.
        """
        if self._interval_ns == 0 or now_ns < self._next_ping_ns or self._sock is None:
            return False
        self._next_ping_ns = now_ns + self._interval_ns
        return self._send(self._WATCHDOG)

    def watchdog_trigger(self) -> bool:
        """WATCHDOG=trigger: ask systemd to act as if the watchdog expired (a fatal fault)."""
        return self.notify("WATCHDOG=trigger")

    def status(self, text: str) -> bool:
        """STATUS=... shown by ``systemctl status``; newlines are folded into spaces."""
        return self.notify(self._status_line(text))

    def stopping(self, status: str | None = None) -> bool:
        """STOPPING=1: shutdown has begun (the safe state is being applied)."""
        if self._sock is None:
            return False
        if status is None:
            return self._send(self._STOPPING)
        return self.notify("STOPPING=1", self._status_line(status))

    def mainpid(self, pid: int | None = None) -> bool:
        """MAINPID=pid (default: this process)."""
        return self.notify(f"MAINPID={os.getpid() if pid is None else int(pid)}")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self.enabled = False

    def __enter__(self) -> Notifier:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        where = self.address if self.enabled else self.disabled_reason
        return (f"Notifier(enabled={self.enabled}, address={where!r}, "
                f"watchdog_interval_s={self.watchdog_interval_s}, sent={self.sent}, "
                f"failed={self.failed})")
