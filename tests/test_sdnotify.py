"""otsm_rt.sdnotify against a real AF_UNIX datagram socket (path and abstract)."""

from __future__ import annotations

import os
import socket
import tempfile
import uuid

import pytest

from otsm_rt.sdnotify import Notifier, parse_watchdog


@pytest.fixture
def server():
    """A notify socket like systemd's: AF_UNIX SOCK_DGRAM bound in a short private tmp dir
    (sun_path is limited to 108 bytes, pytest's tmp_path can be longer)."""
    with tempfile.TemporaryDirectory(prefix="sdn-") as d:
        path = os.path.join(d, "notify")
        s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        s.bind(path)
        s.settimeout(2.0)
        try:
            yield path, s
        finally:
            s.close()


def recv(s: socket.socket) -> bytes:
    return s.recv(4096)


def test_unset_is_a_silent_no_op():
    n = Notifier(env={})
    assert not n.enabled and n.address is None
    assert "NOTIFY_SOCKET" in n.disabled_reason
    assert n.watchdog_interval_s is None
    for call in (n.ready, n.watchdog, n.stopping, n.mainpid):
        assert call() is False
    assert n.status("x") is False
    assert n.watchdog_if_due(10**12) is False
    assert n.sent == 0 and n.failed == 0


def test_messages_over_a_path_socket(server):
    path, s = server
    n = Notifier(env={"NOTIFY_SOCKET": path})
    assert n.enabled and n.address == path
    assert n.ready()
    assert recv(s) == b"READY=1"
    assert n.ready("axis0 READY")
    assert recv(s) == b"READY=1\nSTATUS=axis0 READY"
    assert n.watchdog()
    assert recv(s) == b"WATCHDOG=1"
    assert n.status("state=ACTIVE faults=none")
    assert recv(s) == b"STATUS=state=ACTIVE faults=none"
    assert n.stopping()
    assert recv(s) == b"STOPPING=1"
    assert n.stopping("stopping: signal")
    assert recv(s) == b"STOPPING=1\nSTATUS=stopping: signal"
    assert n.mainpid()
    assert recv(s) == f"MAINPID={os.getpid()}".encode()
    assert n.mainpid(1234)
    assert recv(s) == b"MAINPID=1234"
    assert n.sent == 8 and n.failed == 0
    n.close()
    assert not n.enabled and n.watchdog() is False


def test_status_cannot_inject_other_assignments(server):
    path, s = server
    n = Notifier(env={"NOTIFY_SOCKET": path})
    n.status("ok\nREADY=1\r\nWATCHDOG=trigger")
    msg = recv(s)
    assert msg.count(b"\n") == 0
    assert msg.startswith(b"STATUS=")


def test_abstract_socket():
    name = f"otsm-test-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(b"\0" + name.encode())
    s.settimeout(2.0)
    try:
        n = Notifier(env={"NOTIFY_SOCKET": "@" + name})
        assert n.enabled and n.address == "@" + name
        assert n.ready()
        assert recv(s) == b"READY=1"
    finally:
        s.close()


def test_watchdog_interval_is_half_of_watchdog_usec(server):
    path, _ = server
    n = Notifier(env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"})
    assert n.watchdog_usec == 2_000_000
    assert n.watchdog_interval_s == pytest.approx(1.0)
    assert n.watchdog_enabled


@pytest.mark.parametrize(("env", "why"), [
    ({}, "not set"),
    ({"WATCHDOG_USEC": "abc"}, "not an integer"),
    ({"WATCHDOG_USEC": "0"}, "not positive"),
    ({"WATCHDOG_USEC": "-5"}, "not positive"),
    ({"WATCHDOG_USEC": "1000", "WATCHDOG_PID": "1"}, "another process"),
    ({"WATCHDOG_USEC": "1000", "WATCHDOG_PID": "x"}, "not an integer"),
])
def test_watchdog_off(env, why):
    n = Notifier(env={"NOTIFY_SOCKET": "/nonexistent/sock", **env})
    assert n.watchdog_interval_s is None and not n.watchdog_enabled
    assert why in n.watchdog_reason


def test_watchdog_pid_of_this_process_is_honoured():
    usec, why = parse_watchdog({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": str(os.getpid())},
                               os.getpid())
    assert usec == 500_000 and why is None


def test_watchdog_if_due_paces_at_half_the_interval(server):
    path, s = server
    n = Notifier(env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"})  # ping every 1 s
    t0 = 10**12
    sent = [n.watchdog_if_due(t0 + int(dt * 1e9)) for dt in (0, 0.2, 0.999, 1.0, 1.5, 2.0, 2.01)]
    assert sent == [True, False, False, True, False, True, False]
    for _ in range(3):
        assert recv(s) == b"WATCHDOG=1"


def test_watchdog_if_due_without_watchdog_sends_nothing(server):
    path, _ = server
    n = Notifier(env={"NOTIFY_SOCKET": path})
    assert n.watchdog_if_due(10**12) is False and n.sent == 0


def test_missing_socket_is_counted_never_raised():
    with tempfile.TemporaryDirectory(prefix="sdn-") as d:
        n = Notifier(env={"NOTIFY_SOCKET": os.path.join(d, "absent")})
        assert n.enabled
        assert n.watchdog() is False
        assert n.ready() is False
        assert n.failed == 2 and n.sent == 0
        assert "ENOENT" in n.last_error


def test_closed_receiver_is_counted(server):
    path, s = server
    n = Notifier(env={"NOTIFY_SOCKET": path})
    s.close()
    os.unlink(path)
    assert n.watchdog() is False and n.failed == 1


def test_full_receiver_never_blocks_the_sender(server):
    """systemd not reading (a hung PID 1): sends fail with EAGAIN, they do not block the loop."""
    path, s = server
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)
    n = Notifier(env={"NOTIFY_SOCKET": path})
    for _ in range(100_000):
        if not n.watchdog():
            break
    assert n.failed >= 1
    assert "EAGAIN" in n.last_error or "EWOULDBLOCK" in n.last_error
    sent_before = n.sent
    s.recv(4096)  # the receiver drains one: sending works again
    assert n.watchdog() and n.sent == sent_before + 1


@pytest.mark.parametrize(("value", "why"), [
    ("relative/path", "neither an absolute path"),
    ("vsock:2:1234", "neither an absolute path"),
    ("/" + "x" * 200, "longer than"),
    ("@" + "x" * 200, "longer than"),
])
def test_unusable_addresses_disable_with_a_reason(value, why):
    n = Notifier(env={"NOTIFY_SOCKET": value})
    assert not n.enabled and why in n.disabled_reason
    assert n.ready() is False and n.failed == 0


def test_unset_environment(monkeypatch, server):
    path, s = server
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    n = Notifier(unset_environment=True)
    assert n.enabled and n.watchdog_interval_s == pytest.approx(0.5)
    for key in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
        assert key not in os.environ
    assert n.ready() and recv(s) == b"READY=1"  # still works after unsetting


def test_reads_os_environ_by_default(monkeypatch, server):
    path, s = server
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    n = Notifier()
    assert n.enabled and os.environ["NOTIFY_SOCKET"] == path
    assert n.watchdog() and recv(s) == b"WATCHDOG=1"
