#!/usr/bin/env python3
"""Run one command inside a user-mode-Linux guest that has SocketCAN (vcan0) up.

Why: this machine's kernel (and CI's) has no CAN, but Debian's ``user-mode-linux`` kernel has
every CAN module. The guest uses the host's own root filesystem (hostfs), so the same checkout
and venv run unchanged inside; only /proc, /sys, /dev, /run, /dev/shm and /tmp are fresh in the
guest. The command's stdout and stderr stream back live on two separate consoles, its exit code
is returned, and the guest is powered off and every host process and temp file it used is
removed on every path (normal exit, failure, Ctrl-C/SIGTERM, timeout, kernel panic).

Usage::

    python3 tools/uml_run.py [--timeout S] [--mem 1G] [--cpu N] [--channel vcan0 ...]
                             [--share DIR ...] [--keep-log] [-v] -- CMD ARGS...
    python3 tools/uml_run.py --check          # exit 0 when a guest can be started here

The command gets the caller's environment (less NOTIFY_SOCKET and other systemd context, plus
OTSM_UML_GUEST=1), the caller's cwd, stdin from /dev/null and pipes for stdout/stderr. Host dirs
under /tmp, /run and /dev/shm are hidden in the guest except the cwd, $VIRTUAL_ENV, the
command's own dir, existing paths named in the command and ``--share`` dirs, which are mounted
through at the same path. The guest runs as root on one guest CPU, pinned to one host CPU.

Exit status: the command's own exit code; 124 on timeout; 125 when the guest could not run the
command (user-mode-linux missing, boot failure, kernel panic, CAN modules not loading); 127 when
the command does not exist; 130/143 when the runner was interrupted (SIGINT/SIGTERM).

Standard library only: importable as ``otsm_tools.testbed.uml`` (``run_in_guest``) and runnable as a
plain script from a fresh clone before anything is installed.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import os
import re
import secrets
import selectors
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import BinaryIO

UML_KERNEL = "/usr/bin/linux.uml"
UML_MODULES = "/usr/lib/uml/modules"
CAN_MODULES = ("can", "can-raw", "can-bcm", "vcan")
DEFAULT_CHANNELS = ("vcan0",)
DEFAULT_MEM = "1G"
DEFAULT_BOOT_TIMEOUT = 120.0
EXIT_TIMEOUT = 124
EXIT_GUEST_ERROR = 125
EXIT_NOT_FOUND = 127
APT_PACKAGES = "user-mode-linux kmod iproute2 gcc libc6-dev"
SYSTEM_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"

# Fresh in the guest (tmpfs/devtmpfs/proc/sysfs): host paths below these are hidden there unless
# shared explicitly. /proc, /sys and /dev cannot be shared at all.
_TMPFS_ROOTS = ("/tmp", "/run", "/dev/shm")
_UNSHAREABLE_ROOTS = ("/proc", "/sys", "/dev")
# Host-only context that would mislead programs in the guest (no systemd, no notify socket there).
_DROP_ENV = frozenset(
    {
        "NOTIFY_SOCKET",
        "WATCHDOG_PID",
        "WATCHDOG_USEC",
        "LISTEN_PID",
        "LISTEN_FDS",
        "LISTEN_FDNAMES",
        "JOURNAL_STREAM",
        "INVOCATION_ID",
    }
)
_SAFE_PATH = re.compile(r"^/[A-Za-z0-9_./+@-]*$")
_CHANNEL = re.compile(r"^[A-Za-z0-9_.-]{1,15}$")
_MEM = re.compile(r"^[1-9][0-9]*[KMG]?$")
_ENV_NAME = re.compile(r"^[^=\0]+$")

# Debian's UML 6.1 restores a thread's FPU state with PTRACE_SETREGSET(NT_X86_XSTATE) using a
# fixed 832-byte buffer (x87/SSE/AVX). Hosts whose XSAVE area is larger (AVX-512, AMX, PKU: this
# one is 11008 bytes) reject that with EFAULT and the guest's init dies at its first instruction
# ("userspace - ptrace set fp regs failed, errno = 14"). This LD_PRELOAD shim keeps the full host
# state of every saved register buffer and hands the kernel a whole XSAVE area, so guest threads
# keep their complete vector state across context switches. It is a no-op where sizes match.
_XSAVE_SHIM_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "xsave_shim.c")


class UmlError(RuntimeError):
    """The guest could not run the command (the message says why and what to do)."""


class UmlUnavailable(UmlError):
    """user-mode-linux (or a tool the guest needs) is not installed on this host."""


class GuestError(UmlError):
    """The guest failed to boot, panicked, or could not set up CAN."""


@dataclass
class GuestResult:
    """Outcome of one guest run; ``returncode`` is the command's (124 on timeout)."""

    returncode: int
    timed_out: bool = False
    boot_s: float | None = None
    elapsed_s: float = 0.0
    cpu: int | None = None
    log_path: str | None = None
    log_tail: list[str] = field(default_factory=list)


# ----------------------------------------------------------------------------- host checks


def _which(name: str) -> str | None:
    return shutil.which(name, path=SYSTEM_PATH + ":" + os.environ.get("PATH", ""))


def find_kernel(kernel: str | None = None) -> str:
    """Path of the UML kernel; UmlUnavailable (with the apt-get line) when not installed."""
    path = kernel or os.environ.get("OTSM_UML_KERNEL") or UML_KERNEL
    if not (os.path.isfile(path) and os.access(path, os.X_OK)):
        raise UmlUnavailable(
            f"user-mode-linux is not installed ({path} not found); "
            f"install it with: apt-get install {APT_PACKAGES}"
        )
    return path


def kernel_version(kernel: str) -> str:
    """The UML kernel's release (``linux.uml --version``), used to find its modules."""
    try:
        out = subprocess.run(
            [kernel, "--version"], capture_output=True, text=True, timeout=30, check=False
        ).stdout.strip()
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise UmlUnavailable(f"cannot run {kernel} --version: {exc}") from exc
    if not re.fullmatch(r"[0-9][A-Za-z0-9._+-]*", out):
        raise UmlUnavailable(f"{kernel} --version printed {out!r}, not a kernel release")
    return out


def module_paths(moddir: str, names: Iterable[str] = CAN_MODULES) -> list[str]:
    """Absolute .ko paths to insmod, dependencies first (from ``modules.dep``).

    Loading by path means the guest needs no /lib/modules (absent on many hosts and containers)
    and nothing is written to the host. Built-in modules are skipped.
    """
    dep_file = os.path.join(moddir, "modules.dep")
    try:
        with open(dep_file, encoding="utf-8") as fh:
            lines = fh.read().splitlines()
    except OSError as exc:
        raise UmlUnavailable(
            f"cannot read {dep_file} ({exc}); reinstall user-mode-linux (apt-get install "
            "--reinstall user-mode-linux)"
        ) from exc
    builtin: set[str] = set()
    with contextlib.suppress(OSError), open(os.path.join(moddir, "modules.builtin")) as fh:
        builtin = {_mod_name(line.strip()) for line in fh if line.strip()}

    deps: dict[str, list[str]] = {}
    by_name: dict[str, str] = {}
    for line in lines:
        if ":" not in line:
            continue
        mod, _, rest = line.partition(":")
        deps[mod] = rest.split()
        by_name[_mod_name(mod)] = mod

    order: list[str] = []

    def visit(mod: str, chain: tuple[str, ...]) -> None:
        if mod in order or mod in chain:
            return
        for dep in reversed(deps.get(mod, [])):
            visit(dep, chain + (mod,))
        order.append(mod)

    for name in names:
        key = _mod_name(name)
        if key in by_name:
            visit(by_name[key], ())
        elif key not in builtin:
            raise UmlUnavailable(f"module {name!r} is not in {dep_file}: this UML build lacks it")
    return [os.path.join(moddir, mod) for mod in order]


def _mod_name(path: str) -> str:
    base = os.path.basename(path)
    base = re.sub(r"\.ko(\.(xz|gz|zst))?$", "", base)
    return base.replace("-", "_")


def check_host(kernel: str | None = None, need_can: bool = True) -> str:
    """Raise UmlUnavailable naming what is missing; return the kernel path when all is there."""
    path = find_kernel(kernel)
    missing = [tool for tool in ("insmod", "ip", "stty", "mkfifo", "mount") if not _which(tool)]
    if missing:
        pkgs = {
            "insmod": "kmod",
            "ip": "iproute2",
            "stty": "coreutils",
            "mkfifo": "coreutils",
            "mount": "mount",
        }
        raise UmlUnavailable(
            f"the guest needs {', '.join(missing)}: apt-get install "
            + " ".join(sorted({pkgs[m] for m in missing}))
        )
    if need_can:
        module_paths(os.path.join(UML_MODULES, kernel_version(path)))
    return path


def uml_reason(kernel: str | None = None) -> str | None:
    """None when a guest can be started here, else why not (for tools deciding native vs UML)."""
    try:
        check_host(kernel)
    except UmlError as exc:
        return str(exc)
    return None


# ----------------------------------------------------------------------------- host resources


def pick_cpu(sample_s: float = 0.05) -> int:
    """The most idle CPU this process may use (ties: the highest number).

    Pinning UML (kernel and all its host processes) to one CPU halves its ptrace/syscall cost.
    """
    allowed = sorted(os.sched_getaffinity(0))
    if len(allowed) == 1:
        return allowed[0]

    def idle() -> dict[int, int]:
        out: dict[int, int] = {}
        with open("/proc/stat") as fh:
            for line in fh:
                m = re.match(r"cpu(\d+) (.*)", line)
                if m:
                    vals = [int(v) for v in m.group(2).split()]
                    out[int(m.group(1))] = vals[3] + (vals[4] if len(vals) > 4 else 0)
        return out

    try:
        before = idle()
        time.sleep(sample_s)
        after = idle()
    except (OSError, ValueError):
        return allowed[-1]
    return max(allowed, key=lambda c: (after.get(c, 0) - before.get(c, 0), c))


def _mem_bytes(mem: str) -> int:
    scale = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}
    return int(mem[:-1]) * scale[mem[-1]] if mem[-1] in scale else int(mem)


def _memory_dir(mem: str, workdir: str | None = None) -> str:
    """Where UML's guest-memory file goes: /dev/shm when it fits there (tmpfs, exec), else tmp."""
    need = _mem_bytes(mem) + (64 << 20)
    bases = [workdir] if workdir else ["/dev/shm", tempfile.gettempdir(), "/tmp", "/var/tmp"]
    for base in bases:
        try:
            st = os.statvfs(base)
        except OSError:
            continue
        if st.f_flag & os.ST_NOEXEC or st.f_flag & os.ST_RDONLY:
            continue
        if st.f_bavail * st.f_frsize >= need and os.access(base, os.W_OK):
            return tempfile.mkdtemp(prefix="otsm-uml-mem-", dir=base)
    raise UmlError(f"no writable, exec-capable temp dir has room for the guest's {mem} memory")


def cache_dir() -> str:
    """Where the guests' build products are kept across runs: ``$XDG_CACHE_HOME/otsm-rt``."""
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(root, "otsm-rt")


def _build_shim(workdir: str) -> str | None:
    """Compile the XSAVE ptrace shim (cached by source hash); None when no C compiler."""
    cc = _which("cc") or _which("gcc")
    if cc is None:
        return None
    with open(_XSAVE_SHIM_PATH, encoding="utf-8") as fh:
        source = fh.read()
    digest = hashlib.sha256(source.encode()).hexdigest()[:16]
    cached = os.path.join(cache_dir(), f"uml-xsave-shim-{digest}.so")
    if os.path.isfile(cached):
        return cached
    src = os.path.join(workdir, "xsave_shim.c")
    with open(src, "w") as fh:
        fh.write(source)
    out = os.path.join(workdir, "xsave_shim.so")
    proc = subprocess.run(
        [cc, "-O2", "-shared", "-fPIC", "-o", out, src, "-ldl"],
        capture_output=True,
        text=True,
        check=False,
    )
    if proc.returncode != 0:
        print(f"otsm-uml: warning: cannot build the XSAVE shim:\n{proc.stderr}", file=sys.stderr)
        return None
    try:
        os.makedirs(os.path.dirname(cached), exist_ok=True)
        tmp = f"{cached}.{os.getpid()}.tmp"
        shutil.copyfile(out, tmp)
        os.replace(tmp, cached)
        return cached
    except OSError:
        return out  # cache not writable: use the per-run copy


# ----------------------------------------------------------------------------- guest script


def safe_path(path: str, what: str) -> str:
    if not _SAFE_PATH.match(path) or "," in path:
        raise UmlError(
            f"{what} {path!r} contains characters hostfs/the kernel command line cannot "
            "carry (use a path of letters, digits and _./+@-)"
        )
    return path


def _under(path: str, roots: Iterable[str]) -> str | None:
    for root in roots:
        if path == root or path.startswith(root.rstrip("/") + "/"):
            return root
    return None


def guest_shares(paths: Iterable[str]) -> list[str]:
    """Host dirs that must be re-mounted in the guest because they sit under a fresh tmpfs.

    Returned outermost first, nested duplicates dropped (a parent's hostfs mount shows them).
    """
    wanted: set[str] = set()
    for raw in paths:
        if not raw:
            continue
        real = os.path.realpath(raw)
        if not os.path.isdir(real):
            real = os.path.dirname(real)
        bad = _under(real, _UNSHAREABLE_ROOTS)
        if bad and not _under(real, _TMPFS_ROOTS):
            raise UmlError(f"cannot share {raw}: {bad} is the guest's own in the UML guest")
        if _under(real, _TMPFS_ROOTS) and real not in _TMPFS_ROOTS:
            wanted.add(safe_path(real, "shared directory"))
        elif real in _TMPFS_ROOTS:
            raise UmlError(f"cannot share all of {real}; share a directory below it")
    out: list[str] = []
    for path in sorted(wanted, key=lambda p: (p.count("/"), p)):
        if not _under(path, out):
            out.append(path)
    return out


def argv_shares(cmd: Sequence[str], cwd: str) -> list[str]:
    """Host dirs under the guest's tmpfs roots that the command names (``/tmp/x/t.py``,
    ``--junitxml=/tmp/r/out.xml``): shared so the command sees the files it was given.
    Paths that cannot be shared (a bare /tmp, odd characters) are left to fail in the guest."""
    out: list[str] = []
    for arg in cmd[1:]:
        if arg.startswith("-") and "=" in arg:
            arg = arg.split("=", 1)[1]
        if not arg or "\0" in arg:
            continue
        path = os.path.realpath(os.path.join(cwd, arg))
        if not _under(path, _TMPFS_ROOTS):
            continue
        if not os.path.exists(path):
            path = os.path.dirname(path)
            if not os.path.isdir(path):
                continue
        try:
            out += guest_shares([path])
        except UmlError:
            continue
    return out


def guest_env(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment the command gets in the guest: the caller's, less host-only context."""
    src = dict(os.environ if env is None else env)
    out = {k: v for k, v in src.items() if k not in _DROP_ENV and _ENV_NAME.match(k)}
    out["OTSM_UML_GUEST"] = "1"
    return out


def render_init(
    *,
    token: str,
    spec_dir: str,
    cmd: Sequence[str],
    cwd: str,
    env: Mapping[str, str],
    modules: Sequence[str],
    channels: Sequence[str],
    shares: Sequence[str],
) -> str:
    """The guest's PID 1: mounts, shares, CAN up, the command, exit code out, power off."""
    q = shlex.quote
    lines = [
        "#!/bin/sh",
        "# otsm-rt UML guest init (PID 1), generated by tools/uml_run.py for one run.",
        "PATH=/usr/sbin:/usr/bin:/sbin:/bin; export PATH",
        f"T={q(token)}",
        f"D={q(spec_dir)}",
        "off() { sync; echo o > /proc/sysrq-trigger; sleep 60; }",
        'fail() { printf \'\\n%s setup-failed %s\\n\' "$T" "$*"; off; }',
        "mount -t proc proc /proc || fail 'cannot mount /proc'",
        "mount -t sysfs sysfs /sys || fail 'cannot mount /sys'",
        "grep -q '^[^ ]* /dev devtmpfs' /proc/mounts ||"
        " mount -t devtmpfs devtmpfs /dev || fail 'cannot mount /dev'",
        "mkdir -p /dev/pts /dev/shm",
        "mount -t devpts -o gid=5,mode=620,ptmxmode=666 devpts /dev/pts"
        " || fail 'cannot mount /dev/pts'",
        "[ -e /dev/fd ] || ln -s /proc/self/fd /dev/fd",
        "[ -e /dev/stdin ] || ln -s /proc/self/fd/0 /dev/stdin",
        "[ -e /dev/stdout ] || ln -s /proc/self/fd/1 /dev/stdout",
        "[ -e /dev/stderr ] || ln -s /proc/self/fd/2 /dev/stderr",
        "mount -t tmpfs -o mode=1777 tmpfs /dev/shm || fail 'cannot mount /dev/shm'",
        "mount -t tmpfs -o mode=755 tmpfs /run || fail 'cannot mount /run'",
        "mount -t tmpfs -o mode=1777 tmpfs /tmp || fail 'cannot mount /tmp'",
        "echo otsm-uml > /proc/sys/kernel/hostname",
    ]
    for path in shares:
        lines.append(
            f"mkdir -p {q(path)} && mount -t hostfs -o {q(path)} none {q(path)}"
            f" || fail {q('cannot share ' + path + ' into the guest')}"
        )
    for var, mode in (("TMPDIR", "1777"), ("XDG_RUNTIME_DIR", "700")):
        val = env.get(var, "")
        if val.startswith("/") and _under(val, _TMPFS_ROOTS) and not _under(val, shares):
            lines.append(f"mkdir -p -m {mode} {q(val)} 2>/dev/null")
    lines.append("ip link set lo up || fail 'cannot bring up lo'")
    for mod in modules:
        lines.append(
            f"insmod {q(mod)} || fail {q('cannot load CAN module ' + mod + ' (insmod failed)')}"
        )
    for ch in channels:
        lines.append(
            f"ip link add dev {ch} type vcan && ip link set up {ch}"
            f" || fail {q('cannot bring up ' + ch + ' (ip link add type vcan)')}"
        )
    # CAN frames are delivered in softirq context. With the controller and the plant at
    # SCHED_FIFO 80 on the guest's one CPU, a normal-priority ksoftirqd would starve and frames
    # would reach sockets late; give it FIFO 90, as on an RT target (see controller.yaml).
    lines.append(
        "for d in /proc/[0-9]*; do read -r c < $d/comm 2>/dev/null || continue; "
        "case $c in ksoftirqd/*) chrt -f -p 90 ${d#/proc/} >/dev/null 2>&1;; esac; done"
    )
    envs = " ".join(q(f"{k}={v}") for k, v in sorted(env.items()))
    argv = " ".join(q(a) for a in cmd)
    not_cwd = q(f"otsm-uml: cannot enter {cwd} in the guest")
    lines += [
        "stty -F /dev/tty1 -opost -echo 2>/dev/null",
        "stty -F /dev/tty2 -opost -echo 2>/dev/null",
        "mkfifo /run/otsm-uml.out /run/otsm-uml.err || fail 'mkfifo in /run'",
        "cat /run/otsm-uml.out > /dev/tty1 & P1=$!",
        "cat /run/otsm-uml.err > /dev/tty2 & P2=$!",
        "printf '\\n%s ready\\n' \"$T\"",
        f"(cd {q(cwd)} 2>/dev/null || {{ echo {not_cwd} >&2; exit 125; }}",
        f" exec env -i -- {envs} /bin/sh -c 'exec \"$@\"' sh {argv}"
        ") </dev/null >/run/otsm-uml.out 2>/run/otsm-uml.err",
        "RC=$?",
        # A background process the command left behind may hold the pipes open: give the relays
        # 5 s to drain, then stop them so the guest still powers off.
        "(sleep 5; kill $P1 $P2) 2>/dev/null & K=$!",
        "wait $P1 $P2",
        "kill $K 2>/dev/null",
        # stty uses TCSADRAIN: returns once the consoles' buffers reached the host pipes.
        "stty -F /dev/tty1 -opost 2>/dev/null; stty -F /dev/tty2 -opost 2>/dev/null",
        'echo "$RC" > "$D/rc"',
        "sync",
        'printf \'\\n%s exit=%s\\n\' "$T" "$RC"',
        "off",
        "",
    ]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- process control


# $HOME is the run's spec dir and $TMPDIR UML's memory dir (see run_guest); the trap runs only
# when the runner died without cleaning up.
_SUPERVISOR = """ulimit -c 0; U=
trap '[ -n "$U" ] && kill -KILL -"$U" "$U" 2>/dev/null
for d in "$HOME" "$TMPDIR"; do case "$d" in */otsm-uml-*) rm -rf "$d";; esac; done
exit 137' TERM HUP
"$@" & U=$!
echo "$U" > "$HOME/uml.pid"
wait "$U"
"""


def _session_members(sid: int) -> list[int]:
    """Live host processes in session *sid* (UML's kernel, its helpers and its guest processes)."""
    out = []
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat", "rb") as fh:
                stat = fh.read()
        except OSError:
            continue
        fields = stat[stat.rfind(b")") + 2 :].split()
        if len(fields) > 3 and int(fields[3]) == sid and fields[0] != b"Z":
            out.append(int(name))
    return out


def _children(ppid: int) -> list[int]:
    out = []
    with contextlib.suppress(OSError):
        for name in os.listdir(f"/proc/{ppid}/task"):
            with (
                contextlib.suppress(OSError, ValueError),
                open(f"/proc/{ppid}/task/{name}/children") as fh,
            ):
                out += [int(x) for x in fh.read().split()]
    return out


def _guest_sessions(proc: subprocess.Popen, spec_dir: str) -> set[int]:
    """Session ids of everything the run started: the supervisor's and UML's own."""
    sids = {proc.pid, *_children(proc.pid)}
    with contextlib.suppress(OSError, ValueError), open(os.path.join(spec_dir, "uml.pid")) as fh:
        sids.add(int(fh.read().strip()))
    return sids


def _kill_guest(proc: subprocess.Popen, spec_dir: str) -> None:
    """SIGKILL every process of the guest's sessions and reap the supervisor."""
    sids = _guest_sessions(proc, spec_dir)
    for _ in range(50):
        members: list[int] = []
        for sid in sids:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(sid, signal.SIGKILL)
            members += _session_members(sid)
        for pid in members:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=0.1)
        if proc.returncode is not None and not members:
            return
    print(
        f"otsm-uml: warning: guest processes (sessions {sorted(sids)}) survive SIGKILL",
        file=sys.stderr,
    )


def _sink(stream: BinaryIO | int | None, fallback) -> BinaryIO:
    """Where forwarded output goes: a binary stream, a file descriptor, or sys.stdout/stderr."""
    if isinstance(stream, int):
        return os.fdopen(stream, "wb", buffering=0, closefd=False)
    if stream is not None:
        return stream
    with contextlib.suppress(AttributeError, ValueError):
        fallback.flush()
    return getattr(fallback, "buffer", fallback)


def _write(out, data: bytes) -> None:
    """Forward *data* now (flushed: output is live); a reader that went away (``| head``) is
    not an error, the rest of its output is dropped while the command runs to its end."""
    try:
        try:
            out.write(data)
        except TypeError:  # a text stream without .buffer (e.g. some capture objects)
            out.write(data.decode("utf-8", "replace"))
        out.flush()
    except (BrokenPipeError, ValueError, AttributeError):
        pass


class _Terminated(BaseException):
    """SIGTERM/SIGHUP on the CLI runner: unwinds through the cleanup like KeyboardInterrupt."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


@contextlib.contextmanager
def signals_blocked():
    """Keep a second Ctrl-C from interrupting the cleanup half-way."""
    sigs = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP}
    try:
        old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    except (OSError, ValueError):
        old = None
    try:
        yield
    finally:
        if old is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


# ----------------------------------------------------------------------------- the runner


def resolve_cpu(cpu: int | None, pin: bool) -> int | None:
    """The host CPU to pin a guest to (the most idle one unless given); ValueError if not ours."""
    if pin and cpu is None:
        cpu = pick_cpu()
    if cpu is not None and cpu not in os.sched_getaffinity(0):
        raise ValueError(
            f"--cpu {cpu}: not one of this process's CPUs {sorted(os.sched_getaffinity(0))}"
        )
    return cpu


def work_base(workdir: str | None) -> str:
    """Where a run's temp dirs go: *workdir*, else $TMPDIR (or /tmp when it has odd characters)."""
    if workdir:
        return safe_path(os.path.abspath(workdir), "work dir")
    base = tempfile.gettempdir()
    return base if _SAFE_PATH.match(base) else "/tmp"


def new_token() -> str:
    """The per-run marker the guest prefixes its ready/exit/setup-failed console lines with."""
    return "OTSM-UML-" + secrets.token_hex(8)


def run_guest(
    cmd: Sequence[str],
    cwd: str | None = None,
    env: Mapping[str, str] | None = None,
    timeout: float | None = None,
    *,
    channels: Sequence[str] = DEFAULT_CHANNELS,
    can: bool = True,
    mem: str = DEFAULT_MEM,
    cpu: int | None = None,
    pin: bool = True,
    shares: Sequence[str] = (),
    stdout: BinaryIO | int | None = None,
    stderr: BinaryIO | int | None = None,
    keep_log: bool = False,
    verbose: bool = False,
    boot_timeout: float = DEFAULT_BOOT_TIMEOUT,
    kernel: str | None = None,
    workdir: str | None = None,
    kernel_args: Sequence[str] = (),
) -> GuestResult:
    """Boot a guest, run *cmd* in *cwd* with *env*, stream its output, power off, clean up.

    Raises UmlUnavailable / GuestError when the guest cannot run the command; a timeout is not
    an exception (returncode 124). KeyboardInterrupt and other exceptions propagate after the
    guest is killed and every temp file removed. *workdir* holds the run's temp dirs (default:
    $TMPDIR for the guest's init, /dev/shm for its memory).
    """
    if not cmd:
        raise ValueError("no command given")
    if not _MEM.match(mem):
        raise ValueError(f"--mem {mem!r}: expected a size like 512M or 1G")
    channels = list(channels) if can else []
    for ch in channels:
        if not _CHANNEL.match(ch):
            raise ValueError(f"channel {ch!r}: not a valid interface name")
    cwd = os.path.abspath(cwd or os.getcwd())
    if not os.path.isdir(cwd):
        raise ValueError(f"working directory {cwd} does not exist")
    genv = guest_env(env)

    exe = cmd[0]
    if "/" in exe:
        resolved = exe if os.path.isabs(exe) else os.path.join(cwd, exe)
        found = resolved if os.path.isfile(resolved) and os.access(resolved, os.X_OK) else None
    else:
        found = shutil.which(exe, path=genv.get("PATH", os.defpath))
    if found is None:
        _write(_sink(stderr, sys.stderr), f"otsm-uml: {exe}: command not found\n".encode())
        return GuestResult(returncode=EXIT_NOT_FOUND)

    kernel_path = check_host(kernel, need_can=bool(channels))
    modules = (
        module_paths(os.path.join(UML_MODULES, kernel_version(kernel_path))) if channels else []
    )
    for mod in modules:
        safe_path(mod, "module")
    cpu = resolve_cpu(cpu, pin)
    base = work_base(workdir)
    spec_dir = tempfile.mkdtemp(prefix="otsm-uml-", dir=base)
    try:
        token = new_token()
        share_list = guest_shares(
            [
                spec_dir,
                cwd,
                genv.get("VIRTUAL_ENV", ""),
                os.path.dirname(found),
                *shares,
                *argv_shares(cmd, cwd),
            ]
        )
        init = os.path.join(spec_dir, "init")
        with open(init, "w") as fh:
            fh.write(
                render_init(
                    token=token,
                    spec_dir=spec_dir,
                    cmd=list(cmd),
                    cwd=cwd,
                    env=genv,
                    modules=modules,
                    channels=channels,
                    shares=share_list,
                )
            )
        os.chmod(init, 0o755)
        return boot(
            kernel_path,
            ["rootfstype=hostfs", "rootflags=/", "rw", f"init={init}"],
            run_dir=spec_dir,
            token=token,
            rc_file=os.path.join(spec_dir, "rc"),
            timeout=timeout,
            boot_timeout=boot_timeout,
            mem=mem,
            cpu=cpu,
            pin=pin,
            stdout=stdout,
            stderr=stderr,
            keep_log=keep_log,
            verbose=verbose,
            kernel_args=kernel_args,
            mem_base=base if workdir else None,
            what=f"channels {', '.join(channels) or 'none'}",
        )
    finally:
        with signals_blocked():
            shutil.rmtree(spec_dir, ignore_errors=True)


def boot(
    kernel_path: str,
    guest_args: Sequence[str],
    *,
    run_dir: str,
    token: str,
    rc_file: str | None = None,
    timeout: float | None = None,
    boot_timeout: float = DEFAULT_BOOT_TIMEOUT,
    mem: str = DEFAULT_MEM,
    cpu: int | None = None,
    pin: bool = True,
    stdout: BinaryIO | int | None = None,
    stderr: BinaryIO | int | None = None,
    keep_log: bool = False,
    verbose: bool = False,
    kernel_args: Sequence[str] = (),
    mem_base: str | None = None,
    what: str = "",
) -> GuestResult:
    """Boot UML with *guest_args* (its root and init), forward its consoles, always clean up.

    Shared by every guest kind (hostfs root above, the systemd image in systemd_guest.py). The
    guest's side of the protocol: on con0 (the kernel console) ``\\n<token> ready`` once the
    command starts, ``\\n<token> exit=N`` when it ended, ``\\n<token> setup-failed WHY`` when it
    could not start it; the command's stdout/stderr on /dev/tty1 and /dev/tty2 (``stty -opost``).
    *run_dir* (the caller's, removed by the caller) holds UML's pid file and sockets; *rc_file*
    is read when the exit marker was lost. Guest memory goes to *mem_base* or /dev/shm. The
    XSAVE shim is preloaded, the guest is pinned to *cpu*, and UML with every host process it
    started is killed on every path (exit, error, timeout, signal).
    """
    out_sink = _sink(stdout, sys.stdout)
    err_sink = _sink(stderr, sys.stderr)
    mem_dir: str | None = None
    proc: subprocess.Popen | None = None
    pipes: list[int] = []
    log_fh = None
    result = GuestResult(returncode=EXIT_GUEST_ERROR, cpu=cpu)
    try:
        mem_dir = _memory_dir(mem, mem_base)
        shim = _build_shim(run_dir)
        out_r, out_w = os.pipe()
        err_r, err_w = os.pipe()
        log_r, log_w = os.pipe()
        pipes = [out_r, out_w, err_r, err_w, log_r, log_w]
        args = [
            kernel_path,
            *guest_args,
            f"mem={mem}",
            f"uml_dir={run_dir}",
            "umid=guest",
            "con=null",
            "ssl=null",
            f"con0=null,fd:{log_w}",
            f"con1=null,fd:{out_w}",
            f"con2=null,fd:{err_w}",
            # The built-in RAID6 library benchmarks its algorithms for 16 jiffies each at boot
            # (0.85 s of a 1.45 s boot at HZ=100); nothing in the guest uses RAID6.
            "initcall_blacklist=raid6_select_algo",
        ]
        if not (verbose or keep_log):
            args.append("quiet")  # the full boot log only when someone will read it
        args += list(kernel_args)
        if cpu is not None and pin:
            taskset = _which("taskset")
            if taskset:
                args = [taskset, "-c", str(cpu), *args]
            else:
                cpu = result.cpu = None
        # UML calls setsid(), so its kernel, helpers and guest processes form their own session
        # and process group (id = UML's pid). A tiny supervisor shell records that pid, turns off
        # core dumps, and, when the runner dies (even by SIGKILL: parent-death signal), kills
        # the whole UML group.
        supervisor = ["/bin/sh", "-c", _SUPERVISOR, "otsm-uml"]
        setpriv = _which("setpriv")
        if setpriv:
            supervisor = [setpriv, "--pdeathsig", "TERM", *supervisor]
        uml_env = {"PATH": SYSTEM_PATH, "TMPDIR": mem_dir, "HOME": run_dir}
        if shim:
            uml_env["LD_PRELOAD"] = shim
        if keep_log:
            log_base = os.path.dirname(run_dir)
            result.log_path = os.path.join(
                log_base, f"otsm-uml-{os.getpid()}-{int(time.time())}.log"
            )
            log_fh = open(result.log_path, "wb")  # noqa: SIM115 - closed in finally
        if verbose:
            where = f"CPU {cpu}" if cpu is not None else "unpinned"
            detail = f", {what}" if what else ""
            _write(
                err_sink, f"otsm-uml: booting {kernel_path} ({mem}, {where}{detail})\n".encode()
            )
        t0 = time.monotonic()
        proc = subprocess.Popen(
            supervisor + args,
            stdin=subprocess.DEVNULL,
            stdout=log_w,
            stderr=log_w,
            pass_fds=(out_w, err_w, log_w),
            env=uml_env,
            cwd=run_dir,
            start_new_session=True,
        )
        for fd in (out_w, err_w, log_w):
            os.close(fd)
            pipes.remove(fd)

        status = _pump(
            proc,
            {out_r: out_sink, err_r: err_sink, log_r: None},
            log_r,
            token,
            t0,
            timeout,
            boot_timeout,
            log_fh,
            err_sink if verbose else None,
            result,
        )
        result.elapsed_s = time.monotonic() - t0
        if status == "timeout":
            result.timed_out = True
            result.returncode = EXIT_TIMEOUT
            _write(
                err_sink,
                f"otsm-uml: timeout: the run exceeded {timeout:g} s; "
                "the guest was killed (exit 124)\n".encode(),
            )
            return result
        if status == "boot-timeout":
            raise GuestError(
                _explain(f"the guest did not come up within {boot_timeout:g} s", result.log_tail)
            )
        if status.startswith("setup-failed"):
            raise GuestError(
                _explain("guest setup failed: " + status[len("setup-failed ") :], result.log_tail)
            )
        if re.fullmatch(r"exit=\d+", status):
            result.returncode = int(status[5:])
            return result
        if rc_file:
            with contextlib.suppress(OSError, ValueError), open(rc_file) as fh:
                result.returncode = int(fh.read().strip())
                return result
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=1.0)
        raise GuestError(
            _explain(
                _why_no_exit(result.log_tail, proc.returncode, result.boot_s is not None),
                result.log_tail,
            )
        )
    finally:
        with signals_blocked():
            if proc is not None:
                _kill_guest(proc, run_dir)
            for fd in pipes:
                with contextlib.suppress(OSError):
                    os.close(fd)
            if log_fh is not None:
                log_fh.close()
            if mem_dir:
                shutil.rmtree(mem_dir, ignore_errors=True)
            if result.log_path:
                _write(err_sink, f"otsm-uml: guest log kept in {result.log_path}\n".encode())


def _pump(proc, sinks, log_fd, token, t0, timeout, boot_timeout, log_fh, echo, result) -> str:
    """Forward output until the guest is gone; return 'exit=N', 'setup-failed ...', 'timeout',
    'boot-timeout' or '' (no marker seen)."""
    sel = selectors.DefaultSelector()
    for fd in sinks:
        os.set_blocking(fd, False)
        sel.register(fd, selectors.EVENT_READ)
    status = ""
    pending = b""
    tail: list[str] = []
    marker = token.encode()
    exited_at: float | None = None
    marker_at = 0.0
    open_fds = set(sinks)
    try:
        while open_fds:
            now = time.monotonic()
            if timeout is not None and now - t0 > timeout and not status.startswith("exit="):
                return "timeout"
            if result.boot_s is None and not status and now - t0 > boot_timeout:
                return "boot-timeout"
            if exited_at is None and proc.poll() is not None:
                exited_at = now
            if exited_at is not None and now - exited_at > 2.0:
                break  # helpers holding the pipes: the caller kills them; stop waiting
            if status and exited_at is None and now - marker_at > 15.0:
                break  # marker seen but the guest did not power off: kill it
            for key, _ in sel.select(timeout=0.1):
                fd = key.fd
                try:
                    data = os.read(fd, 65536)
                except BlockingIOError:
                    continue
                if not data:
                    sel.unregister(fd)
                    open_fds.discard(fd)
                    continue
                if fd != log_fd:
                    _write(sinks[fd], data)
                    continue
                if log_fh is not None:
                    log_fh.write(data)
                pending += data
                *lines, pending = pending.split(b"\n")
                for raw in lines:
                    line = raw.replace(b"\r", b"")
                    if marker in line:
                        word = line[line.index(marker) + len(marker) :].decode(errors="replace")
                        word = word.strip()
                        if word == "ready":
                            result.boot_s = time.monotonic() - t0
                            if echo is not None:
                                _write(
                                    echo,
                                    f"otsm-uml: guest ready in {result.boot_s:.2f} s\n".encode(),
                                )
                        else:
                            status = word
                            marker_at = time.monotonic()
                        continue
                    text = line.decode("utf-8", "replace")
                    tail.append(text)
                    del tail[:-60]
                    if echo is not None:
                        _write(echo, f"[guest] {text}\n".encode())
    finally:
        sel.close()
        if pending:
            tail.append(pending.replace(b"\r", b"").decode("utf-8", "replace"))
        result.log_tail = tail[-60:]
    return status


def _why_no_exit(tail: Sequence[str], uml_rc: int | None, booted: bool) -> str:
    text = "\n".join(tail)
    if "ptrace set fp regs failed" in text:
        return (
            "the guest's init crashed restoring FPU registers: Debian's UML 6.1 cannot handle "
            "this CPU's XSAVE area (AVX-512/AMX) without uml_run's ptrace shim, which needs a "
            "C compiler: apt-get install gcc libc6-dev"
        )
    for line in tail:
        if "Kernel panic" in line:
            return f"guest kernel panic: {line.strip()}"
    if not booted:
        return f"the guest failed to boot (UML exit status {uml_rc})"
    return f"the guest stopped without reporting the command's exit code (UML exit {uml_rc})"


def _explain(msg: str, tail: Sequence[str]) -> str:
    """*msg* plus the console lines that explain it (around a panic, else the last ones)."""
    if not tail:
        return msg
    lines = list(tail)
    panic = next((i for i, line in enumerate(lines) if "Kernel panic" in line), None)
    if panic is not None:
        shown_lines = lines[max(0, panic - 8) : panic + 6]
    else:
        shown_lines = lines[-25:]
    shown = "\n".join(f"  | {line}" for line in shown_lines)
    return f"{msg}\nguest console:\n{shown}"


def run_in_guest(
    cmd: Sequence[str],
    cwd: str | None = None,
    env: Mapping[str, str] | None = None,
    timeout: float | None = None,
    **options,
) -> int:
    """Run *cmd* in a UML guest with vcan0 up and return its exit code (124 on timeout).

    Options are those of :func:`run_guest` (channels, mem, cpu, shares, stdout, stderr, ...).
    """
    return run_guest(cmd, cwd, env, timeout, **options).returncode


# ----------------------------------------------------------------------------- CLI


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="uml_run.py",
        description="Run a command inside a user-mode-Linux guest with SocketCAN vcan0 up; "
        "exit with the command's exit code.",
        epilog="exit status: the command's; 124 timeout; 125 guest error; 127 command not found",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=None,
        metavar="S",
        help="kill the guest after S seconds (exit 124); default: no limit",
    )
    p.add_argument(
        "--boot-timeout",
        type=float,
        default=DEFAULT_BOOT_TIMEOUT,
        metavar="S",
        help=f"give up when the guest is not up after S s (default {DEFAULT_BOOT_TIMEOUT:g})",
    )
    p.add_argument("--mem", default=DEFAULT_MEM, help="guest memory (default 1G)")
    p.add_argument(
        "--cpu",
        type=int,
        default=None,
        metavar="N",
        help="host CPU to pin the guest to (default: the most idle one)",
    )
    p.add_argument("--no-pin", action="store_true", help="do not pin the guest to one host CPU")
    p.add_argument(
        "--channel",
        action="append",
        default=None,
        metavar="NAME",
        help="vcan interface to bring up (repeatable; default vcan0)",
    )
    p.add_argument("--no-can", action="store_true", help="load no CAN modules, no vcan")
    p.add_argument(
        "--share",
        action="append",
        default=[],
        metavar="DIR",
        help="host dir under /tmp, /run or /dev/shm to make visible in the guest "
        "(the cwd, $VIRTUAL_ENV, the command's dir and existing paths named in the "
        "command are shared automatically)",
    )
    p.add_argument("--keep-log", action="store_true", help="keep the guest console log file")
    p.add_argument(
        "-v", "--verbose", action="store_true", help="show the guest's console (boot log) on stderr"
    )
    p.add_argument("--kernel", default=None, help=f"UML kernel (default {UML_KERNEL})")
    p.add_argument(
        "--kernel-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="extra UML kernel parameter (repeatable), e.g. printk.time=1",
    )
    p.add_argument(
        "--workdir",
        default=None,
        metavar="DIR",
        help="where the run's temp files go (default: $TMPDIR, /dev/shm for memory)",
    )
    p.add_argument(
        "--check",
        action="store_true",
        help="only check that a guest can be started here (exit 0) or say why not",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" in argv:
        i = argv.index("--")
        opts, cmd = argv[:i], argv[i + 1 :]
    else:
        opts, cmd = argv, []
    p = _parser()
    args = p.parse_args(opts)
    if args.check:
        reason = uml_reason(args.kernel)
        if reason:
            print(f"otsm-uml: {reason}", file=sys.stderr)
            return 1
        print("otsm-uml: user-mode-linux with CAN modules is available")
        return 0
    if not cmd:
        p.error("no command: use uml_run.py [options] -- CMD ARGS...")

    def on_signal(signum, _frame):
        raise _Terminated(signum)

    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, on_signal)
    try:
        res = run_guest(
            cmd,
            timeout=args.timeout,
            channels=args.channel or list(DEFAULT_CHANNELS),
            can=not args.no_can,
            mem=args.mem,
            cpu=args.cpu,
            pin=not args.no_pin,
            shares=args.share,
            keep_log=args.keep_log,
            verbose=args.verbose,
            boot_timeout=args.boot_timeout,
            kernel=args.kernel,
            workdir=args.workdir,
            kernel_args=args.kernel_arg,
        )
    except ValueError as exc:
        print(f"otsm-uml: {exc}", file=sys.stderr)
        return 2
    except UmlError as exc:
        print(f"otsm-uml: {exc}", file=sys.stderr)
        return EXIT_GUEST_ERROR
    except KeyboardInterrupt:
        print("otsm-uml: interrupted; the guest was stopped", file=sys.stderr)
        return 130
    except _Terminated as exc:
        print(
            f"otsm-uml: terminated by signal {exc.signum}; the guest was stopped", file=sys.stderr
        )
        return 128 + exc.signum
    if args.verbose and res.boot_s is not None:
        print(
            f"otsm-uml: boot {res.boot_s:.2f} s, total {res.elapsed_s:.2f} s, "
            f"exit {res.returncode}",
            file=sys.stderr,
        )
    return res.returncode


if __name__ == "__main__":
    sys.exit(main())
