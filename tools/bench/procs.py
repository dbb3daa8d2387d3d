"""Child-process supervision for the bench: start, wait for sd_notify READY, stop, collect.

Each child gets its own ``NOTIFY_SOCKET`` (a datagram socket in the run directory, or an abstract
``@name`` when the run directory's path is too long for ``sun_path``), so the bench knows exactly
when the controller's and the emulator's loops run, the same way systemd does. Children run in
their own sessions: a Ctrl-C at the terminal reaches only the bench, which stops them in order.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

_SUN_PATH_MAX = 108  # sizeof(sockaddr_un.sun_path), the NUL included


@dataclass
class Child:
    """One supervised process with its notify socket and log file."""

    name: str
    argv: list[str]
    run_dir: Path
    env: dict[str, str] = field(default_factory=dict)
    proc: subprocess.Popen | None = None
    notify: socket.socket | None = None
    ready: bool = False
    status: str = ""
    messages: list[str] = field(default_factory=list)
    returncode: int | None = None

    @property
    def log_path(self) -> Path:
        return self.run_dir / f"{self.name}.log"

    def start(self) -> None:
        """Bind the notify socket, then start the child in its own session (so a Ctrl-C at the
        terminal reaches only the bench, which then stops the children in order)."""
        self.notify, address = _notify_socket(self.run_dir.resolve() / f"{self.name}.notify",
                                              self.name)
        env = dict(os.environ)
        for key in ("WATCHDOG_USEC", "WATCHDOG_PID"):  # the bench's own systemd context
            env.pop(key, None)
        env.update(self.env)
        env["NOTIFY_SOCKET"] = address
        env.setdefault("PYTHONUNBUFFERED", "1")
        self.returncode = None  # a restarted child is running again: stop it on exit
        self.ready = False
        try:
            with open(self.log_path, "wb") as log:
                self.proc = subprocess.Popen(
                    self.argv, stdout=log, stderr=subprocess.STDOUT, env=env,
                    start_new_session=True
                )
        except OSError:
            self._close_notify()
            raise

    def poll_notify(self) -> None:
        """Drain the notify socket: READY=1 and STATUS= lines."""
        if self.notify is None:
            return
        while True:
            try:
                data = self.notify.recv(4096)
            except (BlockingIOError, OSError):
                return
            for line in data.decode("utf-8", "replace").splitlines():
                self.messages.append(line)
                if line == "READY=1":
                    self.ready = True
                elif line.startswith("STATUS="):
                    self.status = line[len("STATUS=") :]

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def terminate(self, timeout: float = 10.0, signalled: bool = False) -> int:
        """SIGTERM (unless *signalled*: sent already), wait, SIGKILL as last resort. Returns
        the exit code."""
        if self.proc is None:
            return -1
        if self.proc.poll() is None:
            if not signalled:
                self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self.returncode = self.proc.returncode
        self.poll_notify()
        self._close_notify()
        return self.returncode

    def _close_notify(self) -> None:
        if self.notify is None:
            return
        name = self.notify.getsockname()
        self.notify.close()
        self.notify = None
        if isinstance(name, str) and name:  # a path (abstract names vanish with the socket)
            try:
                os.unlink(name)
            except OSError:
                pass

    def log_tail(self, lines: int = 20) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])


def terminate_all(children: list[Child], timeout: float = 10.0) -> None:
    """SIGTERM every child at once, then wait for each (SIGKILL as last resort).

    Why together: several axes stop at the same moment, so no axis runs on while another's
    process exits -- an exiting SCHED_FIFO process holds a one-CPU machine for a while, and a
    loop still running then holds its last command.
    """
    for c in children:
        if c.proc is not None and c.proc.poll() is None:
            c.proc.send_signal(signal.SIGTERM)
    for c in children:
        c.terminate(timeout, signalled=True)


def _notify_socket(path: Path, name: str) -> tuple[socket.socket, str]:
    """A non-blocking datagram socket for sd_notify and its ``NOTIFY_SOCKET`` value.

    In the run directory when the path fits in ``sun_path`` (107 bytes); a deep run directory
    (pytest's tmp dirs, long ``--out``) gets an abstract ``@name`` instead of a bind error.
    """
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        if len(os.fsencode(path)) < _SUN_PATH_MAX:
            if path.exists() or path.is_symlink():
                path.unlink()
            sock.bind(str(path))
            address = str(path)
        else:
            address = f"@otsm-bench-{os.getpid()}-{uuid.uuid4().hex[:12]}-{name}"
            sock.bind("\0" + address[1:])
        sock.setblocking(False)
    except OSError:
        sock.close()
        raise
    return sock, address


def wait_ready(children: list[Child], timeout: float) -> Child | None:
    """Wait until every child said READY=1. Returns the first one that died or timed out."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        pending = []
        for c in children:
            c.poll_notify()
            if not c.alive() and not c.ready:
                return c
            if not c.ready:
                pending.append(c)
        if not pending:
            return None
        time.sleep(0.02)
    for c in children:
        if not c.ready:
            return c
    return None
