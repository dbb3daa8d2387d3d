"""tools/uml_run.py: the user-mode-Linux runner that gives CI a vcan0.

Why these tests: CI trusts the runner's exit code to mean the vcan tests' exit code, and the
machine must be left clean after every run, whatever happened. The guest-booting tests run only
where user-mode-linux is installed; a missing one is a skip locally and a failure under CI=true.
Each boot takes about 1.5-3 s, so they are marked slow (deselect with -m "not slow").
"""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from otsm_tools.testbed import uml as uml_run
from otsm_tools.testbed.uml import GuestError, UmlUnavailable, run_guest, run_in_guest

ROOT = Path(__file__).resolve().parents[1]
RUNNER = ROOT / "tools" / "uml_run.py"
IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
LIVENESS_S = 20.0  # bound for "eventually cleaned up"; a hang guard, not a performance limit


@pytest.fixture(scope="module")
def uml() -> None:
    """Guest tests need linux.uml: skip without it, except under CI=true where that fails."""
    reason = uml_run.uml_reason()
    if reason is None:
        return
    if IN_CI:
        pytest.fail(f"CI=true and the UML guest cannot run: {reason}", pytrace=False)
    pytest.skip(f"no UML guest here: {reason}")


@pytest.fixture
def work(tmp_path: Path) -> Path:
    """The run's temp dir (spec + guest memory), so leftovers can be attributed to this test."""
    d = tmp_path / "work"
    d.mkdir()
    return d


def _guest_processes(marker: str) -> list[tuple[int, str]]:
    """Live processes whose command line mentions *marker* (zombies have none)."""
    out = []
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/cmdline", "rb") as fh:
                cmdline = fh.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if marker in cmdline:
            out.append((int(name), cmdline[:200]))
    return out


def _assert_clean(work: Path) -> None:
    assert _guest_processes(str(work)) == []
    assert list(work.iterdir()) == []


class _Capture(io.RawIOBase):
    """A binary sink that can react to what it receives (for the live-streaming test)."""

    def __init__(self, on_data=None) -> None:
        self.data = bytearray()
        self.on_data = on_data

    def writable(self) -> bool:
        return True

    def write(self, b) -> int:
        self.data += bytes(b)
        if self.on_data is not None:
            self.on_data(bytes(self.data))
        return len(b)


# ----------------------------------------------------------------------------- no guest needed


def test_missing_kernel_says_what_to_install(tmp_path: Path) -> None:
    with pytest.raises(UmlUnavailable, match="apt-get install user-mode-linux"):
        run_in_guest(["true"], kernel=str(tmp_path / "no-linux.uml"))
    reason = uml_run.uml_reason(str(tmp_path / "no-linux.uml"))
    assert reason is not None and "user-mode-linux is not installed" in reason


def test_cli_check_reports_missing_kernel(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, str(RUNNER), "--check", "--kernel", str(tmp_path / "nope")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 1
    assert "apt-get install" in proc.stderr


def test_module_order_puts_dependencies_first(tmp_path: Path) -> None:
    moddir = tmp_path / "6.1.0"
    moddir.mkdir()
    (moddir / "modules.dep").write_text(
        "kernel/net/can/can.ko:\n"
        "kernel/net/can/can-raw.ko: kernel/net/can/can.ko\n"
        "kernel/net/can/can-bcm.ko: kernel/net/can/can.ko\n"
        "kernel/drivers/net/can/dev/can-dev.ko:\n"
        "kernel/drivers/net/can/vcan.ko.xz: kernel/drivers/net/can/dev/can-dev.ko\n"
    )
    (moddir / "modules.builtin").write_text("kernel/net/can/can-gw.ko\n")
    paths = uml_run.module_paths(str(moddir), ["can_raw", "can-bcm", "vcan", "can-gw"])
    rel = [os.path.relpath(p, moddir) for p in paths]
    assert rel == [
        "kernel/net/can/can.ko",
        "kernel/net/can/can-raw.ko",
        "kernel/net/can/can-bcm.ko",
        "kernel/drivers/net/can/dev/can-dev.ko",
        "kernel/drivers/net/can/vcan.ko.xz",
    ]
    with pytest.raises(UmlUnavailable, match="j1939"):
        uml_run.module_paths(str(moddir), ["j1939"])


def test_shares_only_dirs_under_guest_tmpfs(tmp_path: Path) -> None:
    inner = tmp_path / "a" / "b"
    inner.mkdir(parents=True)
    shares = uml_run.guest_shares([str(inner), str(tmp_path / "a"), "/usr/bin", "/run/x/y"])
    if str(tmp_path).startswith(("/tmp/", "/run/", "/dev/shm/")):
        assert str(tmp_path / "a") in shares and str(inner) not in shares
    assert "/usr/bin" not in shares
    assert "/run/x" in shares  # a path that is not a directory shares its parent
    with pytest.raises(uml_run.UmlError, match="guest's own"):
        uml_run.guest_shares(["/proc/self"])
    spaced = tmp_path / "has space"
    spaced.mkdir()
    if str(tmp_path).startswith(("/tmp/", "/run/", "/dev/shm/")):
        with pytest.raises(uml_run.UmlError, match="cannot carry"):
            uml_run.guest_shares([str(spaced)])


def test_guest_env_drops_host_only_context() -> None:
    env = uml_run.guest_env({"PATH": "/bin", "NOTIFY_SOCKET": "/run/x", "CI": "true"})
    assert env == {"PATH": "/bin", "CI": "true", "OTSM_UML_GUEST": "1"}


def test_pick_cpu_is_an_allowed_cpu() -> None:
    assert uml_run.pick_cpu() in os.sched_getaffinity(0)


def test_command_not_found_is_127_without_booting(tmp_path: Path) -> None:
    err = _Capture()
    rc = run_in_guest(["otsm-no-such-command-xyz"], cwd=str(tmp_path), stderr=err)
    assert rc == 127
    assert b"command not found" in err.data


# ----------------------------------------------------------------------------- in the guest


@pytest.mark.slow
@pytest.mark.parametrize("code", [0, 3, 42])
def test_exit_code_is_the_commands(uml, work: Path, code: int) -> None:
    out, err = _Capture(), _Capture()
    res = run_guest(
        ["sh", "-c", f"echo out-{code}; echo err-{code} >&2; exit {code}"],
        stdout=out,
        stderr=err,
        workdir=str(work),
    )
    assert res.returncode == code
    assert out.data == f"out-{code}\n".encode()
    assert err.data == f"err-{code}\n".encode()
    assert res.boot_s is not None and not res.timed_out
    _assert_clean(work)


@pytest.mark.slow
def test_output_streams_live_and_separately(uml, work: Path, tmp_path: Path) -> None:
    go = tmp_path / "go"

    def release(data: bytes) -> None:
        if b"first\n" in data:
            go.touch()

    out, err = _Capture(on_data=release), _Capture()
    # The guest only prints "second" after the host has seen "first": output must arrive while
    # the command still runs, not when it ends. 400 polls bound the wait if it never arrives.
    script = (
        "printf 'first\\n'; printf 'e1\\n' >&2; i=0; "
        "while [ ! -e go ]; do i=$((i+1)); [ $i -gt 400 ] && exit 9; sleep 0.05; done; "
        "printf 'second\\n'; printf 'e2\\n' >&2; head -c 300000 /dev/zero | tr '\\0' x"
    )
    rc = run_in_guest(
        ["sh", "-c", script], cwd=str(tmp_path), stdout=out, stderr=err, workdir=str(work)
    )
    assert rc == 0
    assert out.data == b"first\nsecond\n" + b"x" * 300000
    assert err.data == b"e1\ne2\n"  # \n untouched: no console \r\n translation
    _assert_clean(work)


@pytest.mark.slow
def test_environment_cwd_and_files(uml, work: Path, tmp_path: Path) -> None:
    probe = f"/tmp/otsm-uml-probe-{os.getpid()}"
    env = dict(os.environ)
    env.update(
        {
            "OTSM_ODD": "a b 'c' \"d\" $HOME `x` \\ ; *",
            "OTSM_NL": "line1\nline2",
            "NOTIFY_SOCKET": "/run/systemd/notify",
        }
    )
    script = (
        'printf "%s|%s|%s|%s|%s|%s\\n" "$OTSM_ODD" "$PWD" "$VIRTUAL_ENV" "${NOTIFY_SOCKET-unset}"'
        ' "$OTSM_UML_GUEST" "$(id -u)"; printf "%s" "$OTSM_NL" > from-guest.txt;'
        f" echo guest-only > {probe}; cat /proc/sys/kernel/hostname;"
        " ip -o link show vcan0 | grep -c UP; cat /proc/cpuinfo | grep -c ^processor"
    )
    out = _Capture()
    rc = run_in_guest(
        ["sh", "-c", script], cwd=str(tmp_path), env=env, stdout=out, workdir=str(work)
    )
    assert rc == 0
    lines = out.data.decode().splitlines()
    assert lines[0] == "|".join(
        [
            env["OTSM_ODD"],
            str(tmp_path),
            env.get("VIRTUAL_ENV", ""),
            "unset",
            "1",
            "0",
        ]
    )
    assert lines[1:] == ["otsm-uml", "1", "1"]
    assert (tmp_path / "from-guest.txt").read_text() == "line1\nline2"
    assert not os.path.exists(probe)  # the guest's /tmp is its own tmpfs
    _assert_clean(work)


@pytest.mark.slow
def test_timeout_kills_the_guest_and_returns_124(uml, work: Path) -> None:
    err = _Capture()
    t0 = time.monotonic()
    res = run_guest(
        ["sh", "-c", "echo started; sleep 120"],
        timeout=4,
        stderr=err,
        stdout=_Capture(),
        workdir=str(work),
    )
    assert res.returncode == 124 and res.timed_out
    assert time.monotonic() - t0 < 60  # it did not wait for the command's 120 s
    assert b"timeout" in err.data
    _assert_clean(work)


@pytest.mark.slow
def test_setup_failure_is_a_clear_error(uml, work: Path) -> None:
    # "lo" exists already, so `ip link add dev lo type vcan` fails inside the guest.
    with pytest.raises(GuestError, match="cannot bring up lo"):
        run_in_guest(["true"], channels=["lo"], workdir=str(work), stdout=_Capture())
    _assert_clean(work)


@pytest.mark.slow
def test_guest_kernel_panic_is_a_clear_error(uml, work: Path) -> None:
    with pytest.raises(GuestError, match="guest kernel panic"):
        run_in_guest(
            ["sh", "-c", "echo c > /proc/sysrq-trigger"],
            workdir=str(work),
            stdout=_Capture(),
            stderr=_Capture(),
        )
    _assert_clean(work)


def _start_cli(work: Path) -> subprocess.Popen:
    proc = subprocess.Popen(
        [
            sys.executable,
            str(RUNNER),
            "--workdir",
            str(work),
            "--",
            "sh",
            "-c",
            "echo started; sleep 120",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    assert proc.stdout.readline() == "started\n"
    return proc


def _wait_clean(work: Path) -> None:
    deadline = time.monotonic() + LIVENESS_S
    while time.monotonic() < deadline:
        if not _guest_processes(str(work)) and not list(work.iterdir()):
            return
        time.sleep(0.1)
    _assert_clean(work)


@pytest.mark.slow
@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_cli_interrupted_stops_the_guest(uml, work: Path, sig: int, code: int) -> None:
    proc = _start_cli(work)
    assert _guest_processes(str(work))  # the guest is running
    proc.send_signal(sig)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == code
    assert "the guest was stopped" in err
    _assert_clean(work)


@pytest.mark.slow
def test_runner_killed_leaves_nothing_behind(uml, work: Path) -> None:
    proc = _start_cli(work)
    proc.kill()
    proc.wait()
    _wait_clean(work)


@pytest.mark.slow
def test_cli_returns_the_commands_exit_code(uml, work: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            str(RUNNER),
            "--workdir",
            str(work),
            "--channel",
            "vcan0",
            "--channel",
            "vcan7",
            "--",
            "sh",
            "-c",
            "ip -o link show vcan7 >/dev/null; exit 5",
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 5, proc.stderr
    _assert_clean(work)
