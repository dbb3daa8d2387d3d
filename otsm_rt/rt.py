"""Real-time process setup shared by the controller and the plant emulator.

:func:`setup_realtime` applies, in order: CPU affinity, ``mlockall(MCL_CURRENT|MCL_FUTURE)``,
timer slack, the gc policy and finally SCHED_FIFO (last, so the setup work itself does not run
at real-time priority). Each step records what the process actually got; a refused step
(EPERM, ENOMEM, ENOSYS...) becomes a warning that names the step and the likely cause, never an
exception -- a daemon on a developer laptop must still start, and say clearly why its timing
will be poor.

The notorious case is ``CONFIG_RT_GROUP_SCHED``: SCHED_FIFO fails with EPERM *even as root*
because the process's cpu cgroup has ``cpu.rt_runtime_us = 0`` (systemd service cgroups get no
RT budget by default). :func:`setup_realtime` checks for exactly that and says so.

Scheduling policy and affinity are per thread on Linux: call :func:`setup_realtime` from the
thread that runs the loop, before starting other threads (threads created afterwards inherit
the policy; python-can's Notifier threads would then run at RT priority too).
"""

from __future__ import annotations

import ctypes
import errno
import gc
import gzip
import logging
import os
import resource
import signal
import struct
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from otsm_rt.log import event, format_fields, get_logger

__all__ = [
    "GC_MODES",
    "GcGuard",
    "RealtimeReport",
    "RtBudget",
    "System",
    "rt_group_budget",
    "setup_realtime",
]

CAP_IPC_LOCK = 14
CAP_SYS_NICE = 23
PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30
MCL_CURRENT = 1
MCL_FUTURE = 2

GC_MODES = ("freeze", "disable", "off")

_POLICY_NAMES = {
    os.SCHED_OTHER: "SCHED_OTHER",
    os.SCHED_FIFO: "SCHED_FIFO",
    os.SCHED_RR: "SCHED_RR",
    getattr(os, "SCHED_BATCH", 3): "SCHED_BATCH",
    getattr(os, "SCHED_IDLE", 5): "SCHED_IDLE",
    6: "SCHED_DEADLINE",
}
_RESET_ON_FORK = getattr(os, "SCHED_RESET_ON_FORK", 0x40000000)


def policy_name(policy: int) -> str:
    return _POLICY_NAMES.get(policy & ~_RESET_ON_FORK, f"policy{policy}")


def _errname(exc: OSError) -> str:
    return errno.errorcode.get(exc.errno or 0, "error")


class System:
    """The OS interface :func:`setup_realtime` uses; tests substitute a fake or a fake ``root``.

    ``root`` prefixes every /proc and /sys path read (cgroup files, /proc/self/status), so a
    test can lay out a fake cgroup tree in a tmp dir.
    """

    def __init__(self, root: str | os.PathLike[str] = "/") -> None:
        self.root = Path(root)
        self._libc: ctypes.CDLL | None = None

    # -- files -------------------------------------------------------------------------------
    def read_text(self, path: str) -> str | None:
        try:
            return (self.root / path.lstrip("/")).read_text()
        except (OSError, UnicodeDecodeError):
            return None

    def exists(self, path: str) -> bool:
        return (self.root / path.lstrip("/")).exists()

    def kernel_config(self) -> str | None:
        """The running kernel's .config text (/proc/config.gz or /boot/config-<release>)."""
        try:
            return gzip.decompress((self.root / "proc/config.gz").read_bytes()).decode()
        except (OSError, EOFError, gzip.BadGzipFile, UnicodeDecodeError):
            pass
        return self.read_text(f"/boot/config-{os.uname().release}")

    def _status_field(self, key: str) -> str | None:
        text = self.read_text("/proc/self/status") or ""
        for line in text.splitlines():
            if line.startswith(key + ":"):
                return line.split(":", 1)[1].strip()
        return None

    # -- credentials -------------------------------------------------------------------------
    def geteuid(self) -> int:
        return os.geteuid()

    def capabilities(self) -> int | None:
        """Effective capability mask (CapEff), None when unreadable."""
        raw = self._status_field("CapEff")
        try:
            return int(raw, 16) if raw is not None else None
        except ValueError:
            return None

    def seccomp_mode(self) -> int | None:
        """0 none, 1 strict, 2 filter (e.g. systemd SystemCallFilter=/RestrictRealtime=)."""
        raw = self._status_field("Seccomp")
        try:
            return int(raw) if raw is not None else None
        except ValueError:
            return None

    def vm_locked_kb(self) -> int | None:
        raw = self._status_field("VmLck")
        try:
            return int(raw.split()[0]) if raw else None
        except (ValueError, IndexError):
            return None

    def rlimit_rtprio(self) -> tuple[int, int]:
        return resource.getrlimit(resource.RLIMIT_RTPRIO)

    def rlimit_memlock(self) -> tuple[int, int]:
        return resource.getrlimit(resource.RLIMIT_MEMLOCK)

    # -- scheduling --------------------------------------------------------------------------
    def sched_get_priority_range(self, policy: int) -> tuple[int, int]:
        return os.sched_get_priority_min(policy), os.sched_get_priority_max(policy)

    def sched_setscheduler(self, policy: int, priority: int) -> None:
        os.sched_setscheduler(0, policy, os.sched_param(priority))

    def sched_getscheduler(self) -> int:
        return os.sched_getscheduler(0)

    def sched_getpriority(self) -> int:
        return os.sched_getparam(0).sched_priority

    def sched_setaffinity(self, cpus: Iterable[int]) -> None:
        os.sched_setaffinity(0, cpus)

    def sched_getaffinity(self) -> set[int]:
        return os.sched_getaffinity(0)

    # -- libc via ctypes ---------------------------------------------------------------------
    def libc(self) -> ctypes.CDLL:
        if self._libc is None:
            self._libc = ctypes.CDLL(None, use_errno=True)
        return self._libc

    def mlockall(self, flags: int) -> None:
        fn = self.libc().mlockall
        fn.argtypes = [ctypes.c_int]
        fn.restype = ctypes.c_int
        if fn(flags) != 0:
            e = ctypes.get_errno()
            raise OSError(e, os.strerror(e))

    def _prctl(self, option: int, arg: int = 0) -> int:
        fn = self.libc().prctl
        fn.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong,
                       ctypes.c_ulong]
        fn.restype = ctypes.c_int
        rc = fn(option, arg, 0, 0, 0)
        if rc == -1:
            e = ctypes.get_errno()
            raise OSError(e, os.strerror(e))
        return rc

    def set_timerslack(self, ns: int) -> None:
        self._prctl(PR_SET_TIMERSLACK, ns)

    def get_timerslack(self) -> int:
        return self._prctl(PR_GET_TIMERSLACK)

    # -- PM QoS --------------------------------------------------------------------------------
    def cpuidle_driver(self) -> str | None:
        """The cpuidle driver in use (``intel_idle``, ``acpi_idle``, ``haltpoll``...), or None
        where the kernel has none (then there are no idle states to hold off)."""
        text = self.read_text("/sys/devices/system/cpu/cpuidle/current_driver")
        return (text.strip() or None) if text is not None else None

    def hold_cpu_dma_latency(self, us: int) -> int:
        """Open ``/dev/cpu_dma_latency`` and write *us*; the request lasts while the returned
        descriptor stays open (the kernel drops it when the process ends, however it ends)."""
        fd = os.open(CPU_DMA_LATENCY, os.O_WRONLY | os.O_CLOEXEC)
        try:
            os.write(fd, struct.pack("=i", us))
        except OSError:
            os.close(fd)
            raise
        return fd


CPU_DMA_LATENCY = "/dev/cpu_dma_latency"
_HELD: list[int] = []  # PM QoS descriptors held for the life of the process


@dataclass(frozen=True)
class RtBudget:
    """``cpu.rt_runtime_us`` of the process's cpu cgroup (the RT_GROUP_SCHED budget)."""

    path: str
    runtime_us: int
    cgroup: str


def _cgroup_mounts(sys_: System) -> list[tuple[str, str, set[str]]]:
    """(mount point, fstype, options) of cgroup/cgroup2 mounts, from /proc/self/mountinfo."""
    out: list[tuple[str, str, set[str]]] = []
    for line in (sys_.read_text("/proc/self/mountinfo") or "").splitlines():
        left, sep, right = line.partition(" - ")
        if not sep:
            continue
        lf, rf = left.split(), right.split()
        if len(lf) < 5 or len(rf) < 3 or rf[0] not in ("cgroup", "cgroup2"):
            continue
        mount_point = lf[4].replace("\\040", " ")
        out.append((mount_point, rf[0], set(rf[2].split(","))))
    return out


def rt_group_budget(sys_: System | None = None) -> RtBudget | None:
    """Find ``cpu.rt_runtime_us`` for this process's cpu cgroup, or None if the kernel exposes
    none (no CONFIG_RT_GROUP_SCHED, or not readable).

    cgroup v1: the ``cpu`` controller line of /proc/self/cgroup under its mount point;
    cgroup v2: the ``0::`` path under the cgroup2 mount.
    """
    sys_ = sys_ or System()
    mounts = _cgroup_mounts(sys_)
    candidates: list[tuple[str, str]] = []  # (directory, cgroup path)
    for line in (sys_.read_text("/proc/self/cgroup") or "").splitlines():
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        _, controllers, cg_path = parts
        ctrls = set(controllers.split(",")) if controllers else set()
        rel = cg_path.lstrip("/")
        if "cpu" in ctrls:
            dirs = [m for m, fs, opts in mounts if fs == "cgroup" and "cpu" in opts]
            dirs += ["/sys/fs/cgroup/cpu", "/sys/fs/cgroup/cpu,cpuacct",
                     f"/sys/fs/cgroup/{controllers}"]
            candidates += [(f"{d.rstrip('/')}/{rel}".rstrip("/"), cg_path) for d in dirs]
        elif controllers == "":
            dirs = [m for m, fs, _ in mounts if fs == "cgroup2"]
            dirs += ["/sys/fs/cgroup", "/sys/fs/cgroup/unified"]
            candidates += [(f"{d.rstrip('/')}/{rel}".rstrip("/"), cg_path) for d in dirs]
    seen: set[str] = set()
    for directory, cg_path in candidates:
        if directory in seen:
            continue
        seen.add(directory)
        path = f"{directory}/cpu.rt_runtime_us"
        raw = sys_.read_text(path)
        if raw is None:
            continue
        try:
            value = int(raw.strip())
        except ValueError:
            continue
        return RtBudget(path=path, runtime_us=value, cgroup=cg_path)
    return None


def _kernel_has_rt_group_sched(sys_: System) -> bool | None:
    text = sys_.kernel_config()
    if text is None:
        return None
    return "CONFIG_RT_GROUP_SCHED=y" in text


def _has_cap(sys_: System, bit: int) -> bool:
    caps = sys_.capabilities()
    if caps is None:
        return sys_.geteuid() == 0
    return bool((caps >> bit) & 1)


def _seccomp_hint(sys_: System) -> str:
    if sys_.seccomp_mode() == 2:
        return (" A seccomp filter is active (Seccomp: 2): check the unit's RestrictRealtime= "
                "(must not be yes), SystemCallFilter=/SystemCallErrorNumber=, or the container "
                "runtime's seccomp profile.")
    return ""


def _diagnose_sched_eperm(sys_: System, priority: int) -> str:
    euid = sys_.geteuid()
    has_nice = _has_cap(sys_, CAP_SYS_NICE)
    soft, hard = sys_.rlimit_rtprio()
    rlimit_ok = soft == resource.RLIM_INFINITY or soft >= priority
    who = "root" if euid == 0 else f"uid {euid}"
    if has_nice or rlimit_ok:
        why = "CAP_SYS_NICE" if has_nice else f"RLIMIT_RTPRIO={soft}"
        budget = rt_group_budget(sys_)
        if budget is not None and budget.runtime_us == 0:
            return (f"EPERM although {who} has {why}: the kernel has CONFIG_RT_GROUP_SCHED and "
                    f"this process's cpu cgroup {budget.cgroup} has cpu.rt_runtime_us=0 "
                    f"({budget.path}), so no SCHED_FIFO task may run in it. Give the cgroup an "
                    "RT budget (cpu.rt_runtime_us, e.g. 100000, set on each parent first; "
                    "children's sum may not exceed the parent's), run in the root cpu cgroup, "
                    "or use a kernel without CONFIG_RT_GROUP_SCHED."
                    + _seccomp_hint(sys_))
        if budget is None and _kernel_has_rt_group_sched(sys_):
            return (f"EPERM although {who} has {why}: the kernel has CONFIG_RT_GROUP_SCHED "
                    "(cgroup RT budgets) and this process's cgroup has no RT runtime; on cgroup "
                    "v2 such kernels only allow SCHED_FIFO in the root cgroup. Use a kernel "
                    "without CONFIG_RT_GROUP_SCHED or move the process to the root cgroup."
                    + _seccomp_hint(sys_))
        return (f"EPERM although {who} has {why}: likely CONFIG_RT_GROUP_SCHED with no RT "
                "budget for this cgroup, or a container/seccomp policy."
                + _seccomp_hint(sys_))
    return (f"EPERM: SCHED_FIFO needs CAP_SYS_NICE or RLIMIT_RTPRIO >= {priority} "
            f"({who}, RLIMIT_RTPRIO soft={soft} hard={hard}). Under systemd the unit sets "
            f"AmbientCapabilities=CAP_SYS_NICE and LimitRTPRIO=; interactively add an 'rtprio' "
            "entry in /etc/security/limits.d/ for your user." + _seccomp_hint(sys_))


def _fmt_limit(v: int) -> str:
    return "infinity" if v == resource.RLIM_INFINITY else str(v)


def _diagnose_mlockall(sys_: System, exc: OSError) -> str:
    soft, hard = sys_.rlimit_memlock()
    has_lock = _has_cap(sys_, CAP_IPC_LOCK)
    limits = f"RLIMIT_MEMLOCK soft={_fmt_limit(soft)} hard={_fmt_limit(hard)}"
    cap = "has" if has_lock else "lacks"
    if exc.errno in (errno.ENOMEM, errno.EPERM):
        return (f"{_errname(exc)}: cannot lock the process's memory ({limits}, the process "
                f"{cap} CAP_IPC_LOCK); page faults may stall the loop. Set LimitMEMLOCK=infinity "
                "in the unit (and/or AmbientCapabilities=CAP_IPC_LOCK), or a 'memlock' entry in "
                "/etc/security/limits.d/." + _seccomp_hint(sys_))
    if exc.errno == errno.EAGAIN:
        return f"EAGAIN: some of the process's memory could not be locked ({limits})."
    if exc.errno == errno.ENOSYS:
        return "ENOSYS: this kernel/sandbox does not implement mlockall."
    return f"{_errname(exc)}: {exc.strerror or exc}"


@dataclass
class RealtimeReport:
    """What the process actually got, step by step (read back after each step).

    ``sched``/``priority``: policy name and RT priority in effect; ``mlockall``: memory locked;
    ``affinity``: CPUs the thread may run on; ``gc``: ``frozen``/``disabled``/``enabled``;
    ``timer_slack``: ns in effect (None if unknown); ``cpu_dma_latency``: the PM QoS request
    held (``0us``), ``off`` (not asked), ``no-cpuidle`` (nothing to hold: the kernel has no
    idle-state driver) or ``failed``; ``warnings``: one ``step: cause`` each.
    """

    enabled: bool
    sched: str = "unknown"
    priority: int = 0
    mlockall: bool = False
    affinity: tuple[int, ...] = ()
    gc: str = "enabled"
    timer_slack: int | None = None
    cpu_dma_latency: str = "off"
    locked_kb: int | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Every requested step succeeded."""
        return not self.warnings

    def warnings_for(self, step: str) -> list[str]:
        return [w for w in self.warnings if w.startswith(step + ":")]

    @property
    def realtime(self) -> bool:
        return self.sched in ("SCHED_FIFO", "SCHED_RR")

    def fields(self) -> dict[str, Any]:
        return {
            "enabled": self.enabled,
            "sched": self.sched,
            "priority": self.priority,
            "mlockall": self.mlockall,
            "affinity": self.affinity,
            "gc": self.gc,
            "timer_slack_ns": self.timer_slack,
            "cpu_dma_latency": self.cpu_dma_latency,
            "warnings": len(self.warnings),
        }

    def __str__(self) -> str:
        return format_fields(**self.fields())


def _gc_state() -> str:
    if not gc.isenabled():
        return "disabled"
    return "frozen" if gc.get_freeze_count() > 0 else "enabled"


def _apply_gc(mode: str) -> None:
    if mode == "off":
        return
    gc.collect()
    gc.freeze()
    if mode == "disable":
        gc.disable()


def _gc_mode(value: Any) -> str:
    mode = getattr(value, "gc", value)
    if mode is None or mode is False:
        mode = "off"
    if mode not in GC_MODES:
        raise ValueError(f"realtime.gc must be one of {', '.join(GC_MODES)}, got {mode!r}")
    return mode


class GcGuard:
    """Context manager around the RT loop: no full gc pass scanning startup objects inside it.

    ``freeze``: collect, then move every live object to the permanent generation, so automatic
    collections only ever scan the few objects the loop allocates. ``disable``: freeze and turn
    automatic collection off (reference counting still frees acyclic garbage; call
    :meth:`collect` at a safe point, e.g. a state change, to reclaim cycles). ``off``: leave gc
    alone. On exit the permanent generation is released and the enabled flag restored.
    Accepts a mode string or a config object with a ``gc`` attribute.
    """

    def __init__(self, mode: Any = "freeze") -> None:
        self.mode = _gc_mode(mode)
        self._was_enabled: bool | None = None

    def __enter__(self) -> GcGuard:
        self._was_enabled = gc.isenabled()
        _apply_gc(self.mode)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.mode == "off":
            return
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()

    def collect(self, generation: int = 0) -> int:
        """Collect young objects now (a safe point) and re-freeze the survivors."""
        n = gc.collect(generation)
        if self.mode != "off":
            gc.freeze()
        return n


def _cfg(cfg: Any, name: str, default: Any) -> Any:
    return getattr(cfg, name, default)


def setup_realtime(cfg: Any, log: logging.Logger | logging.LoggerAdapter | None = None,
                   system: System | None = None) -> RealtimeReport:
    """Apply ``cfg`` (a RealtimeConfig or any object with its attributes) to this thread.

    Never raises for a refused step; every failure is a warning in the report and a log line
    ``event=rt_step_failed step=... hint="..."``. ``cfg.enabled=False`` changes nothing and
    reports the current state. A malformed ``cfg`` (e.g. unknown gc mode) is a ValueError.
    """
    log = log or get_logger(__name__)
    sys_ = system or System()
    enabled = bool(_cfg(cfg, "enabled", True))
    report = RealtimeReport(enabled=enabled)

    def warn(step: str, hint: str, **extra: Any) -> None:
        report.warnings.append(f"{step}: {hint}")
        event(log, "rt_step_failed", level=logging.WARNING, step=step, **extra, hint=hint)

    gc_mode = _gc_mode(_cfg(cfg, "gc", "freeze"))
    priority = _cfg(cfg, "priority", 80)
    cpus = _cfg(cfg, "cpus", None)
    want_lock = bool(_cfg(cfg, "mlockall", True))
    slack = _cfg(cfg, "timer_slack_ns", 1)
    dma = _cfg(cfg, "cpu_dma_latency_us", None)

    if enabled:
        # 1. CPU affinity
        if cpus is not None:
            cpu_set = _validate_cpus(cpus)
            try:
                sys_.sched_setaffinity(cpu_set)
            except OSError as exc:
                try:
                    allowed = sorted(sys_.sched_getaffinity())
                except OSError:
                    allowed = []
                online = (sys_.read_text("/sys/devices/system/cpu/online") or "?").strip()
                if exc.errno == errno.EINVAL:
                    hint = (f"EINVAL: CPUs {sorted(cpu_set)} are not online or not in this "
                            f"process's cpuset (online {online}, allowed now "
                            f"{','.join(map(str, allowed))}); check realtime.cpus, cpuset "
                            "cgroups and the unit's CPUAffinity=/AllowedCPUs=.")
                else:
                    hint = f"{_errname(exc)}: {exc.strerror or exc}" + _seccomp_hint(sys_)
                warn("affinity", hint, want=sorted(cpu_set), error=_errname(exc))
        # 2. memory locking
        if want_lock:
            try:
                sys_.mlockall(MCL_CURRENT | MCL_FUTURE)
                report.mlockall = True
                soft, _ = sys_.rlimit_memlock()
                if soft != resource.RLIM_INFINITY and not _has_cap(sys_, CAP_IPC_LOCK):
                    # MCL_FUTURE counts every later mapping against the limit: once the
                    # process outgrows it, allocations (thread stacks, arenas) fail.
                    warn("mlockall", f"locked, but under a finite RLIMIT_MEMLOCK={soft} bytes "
                         "without CAP_IPC_LOCK: growing past it makes later allocations fail "
                         "(MemoryError, thread creation). Use LimitMEMLOCK=infinity.")
            except OSError as exc:
                warn("mlockall", _diagnose_mlockall(sys_, exc), error=_errname(exc))
            except AttributeError:
                warn("mlockall", "libc has no mlockall on this platform")
        # 3. timer slack
        if slack is not None:
            try:
                sys_.set_timerslack(int(slack))
            except OSError as exc:
                warn("timer_slack", f"{_errname(exc)}: prctl(PR_SET_TIMERSLACK) failed: "
                     f"{exc.strerror or exc}", error=_errname(exc))
            except AttributeError:
                warn("timer_slack", "libc has no prctl on this platform")
        # 4. PM QoS: keep the CPUs out of idle states slower to leave than *dma* us
        if dma is not None:
            _hold_dma_latency(sys_, int(dma), report, warn)
        # 5. gc policy (GcGuard re-applies it around the loop)
        _apply_gc(gc_mode)
        # 6. SCHED_FIFO, last
        _setup_sched(sys_, priority, warn)

    report.sched, report.priority = _read_sched(sys_)
    try:
        report.affinity = tuple(sorted(sys_.sched_getaffinity()))
    except OSError:
        report.affinity = ()
    report.locked_kb = sys_.vm_locked_kb()
    if not want_lock or not enabled:
        report.mlockall = bool(report.locked_kb)
    try:
        report.timer_slack = sys_.get_timerslack()
    except (OSError, AttributeError):
        report.timer_slack = None
    report.gc = _gc_state()

    if enabled and cpus is not None and not report.warnings_for("affinity"):
        want = set(_validate_cpus(cpus))
        if set(report.affinity) != want:
            warn("affinity", f"asked for CPUs {sorted(want)} but the thread may run on "
                 f"{list(report.affinity)}")
    if not enabled:
        event(log, "realtime", level=logging.INFO, disabled=True,
              hint="realtime.enabled=false: no SCHED_FIFO, mlockall or affinity changes",
              **{k: v for k, v in report.fields().items() if k != "enabled"})
    else:
        event(log, "realtime", level=logging.INFO if report.ok else logging.WARNING,
              **report.fields())
    return report


def _hold_dma_latency(sys_: System, us: int, report: RealtimeReport, warn: Any) -> None:
    """Why: measured on the host (issue 14, benchmarks/bench_hotpath.py), an idle vCPU leaving
    its halt state triples the controller's answer time (p50 73 -> 25 us, CPU 6.4-8.0 -> 2.7-3.3 %
    with 0 held), because the caches are cold after each 1 ms nap. cyclictest does the same by
    default. The cost is power: the CPU polls instead of halting while the daemon runs."""
    driver = sys_.cpuidle_driver()
    try:
        fd = sys_.hold_cpu_dma_latency(us)
    except OSError as exc:
        if driver is None and exc.errno == errno.ENOENT:
            report.cpu_dma_latency = "no-cpuidle"
            return
        report.cpu_dma_latency = "failed"
        if exc.errno == errno.ENOENT:
            hint = (f"ENOENT: no {CPU_DMA_LATENCY} although cpuidle driver {driver!r} is in use: "
                    "systemd's PrivateDevices=yes hides it. The shipped units leave PM QoS to "
                    "otsm-cpu-latency.service (and set realtime.cpu_dma_latency_us=null); a unit "
                    "of your own needs root, BindPaths=/dev/cpu_dma_latency and "
                    "DeviceAllow=/dev/cpu_dma_latency w")
        elif exc.errno in (errno.EACCES, errno.EPERM):
            hint = (f"{_errname(exc)}: {CPU_DMA_LATENCY} is root's (mode 0600): run as root, or "
                    "let otsm-cpu-latency.service (root) hold it and set "
                    "realtime.cpu_dma_latency_us=null; until then the CPU may enter deep idle "
                    "states between frames")
        else:
            hint = f"{_errname(exc)}: {exc.strerror or exc}"
        warn("cpu_dma_latency", hint, want_us=us, error=_errname(exc))
        return
    _HELD.append(fd)
    report.cpu_dma_latency = f"{us}us"


def _validate_cpus(cpus: Any) -> set[int]:
    try:
        cpu_set = {int(c) for c in cpus}
    except (TypeError, ValueError):
        raise ValueError(f"realtime.cpus must be a list of CPU numbers, got {cpus!r}") from None
    if not cpu_set or any(c < 0 for c in cpu_set):
        raise ValueError(f"realtime.cpus must be non-empty CPU numbers >= 0, got {cpus!r}")
    return cpu_set


def _read_sched(sys_: System) -> tuple[str, int]:
    try:
        return policy_name(sys_.sched_getscheduler()), sys_.sched_getpriority()
    except (OSError, AttributeError):
        return "unknown", 0


def _setup_sched(sys_: System, priority: Any, warn: Any) -> None:
    try:
        lo, hi = sys_.sched_get_priority_range(os.SCHED_FIFO)
    except (OSError, AttributeError):
        lo, hi = 1, 99
    if isinstance(priority, bool) or not isinstance(priority, int) or not lo <= priority <= hi:
        warn("sched", f"realtime.priority={priority!r} is outside SCHED_FIFO's {lo}..{hi}; "
             "SCHED_FIFO not requested")
        return
    policy = os.SCHED_FIFO
    try:
        # Keep SCHED_RESET_ON_FORK if systemd set it (CPUSchedulingResetOnFork=yes): clearing it
        # needs CAP_SYS_NICE, and children should not inherit RT priority anyway.
        if sys_.sched_getscheduler() & _RESET_ON_FORK:
            policy |= _RESET_ON_FORK
    except (OSError, AttributeError):
        pass
    try:
        sys_.sched_setscheduler(policy, priority)
    except OSError as exc:
        if exc.errno == errno.EPERM:
            hint = _diagnose_sched_eperm(sys_, priority)
        elif exc.errno == errno.ENOSYS:
            hint = "ENOSYS: this kernel/sandbox does not implement sched_setscheduler."
        elif exc.errno == errno.EINVAL:
            hint = f"EINVAL: the kernel rejected SCHED_FIFO priority {priority}."
        else:
            hint = f"{_errname(exc)}: {exc.strerror or exc}"
        warn("sched", hint, want=f"SCHED_FIFO/{priority}", error=_errname(exc))
        return
    got, got_prio = _read_sched(sys_)
    if got != "SCHED_FIFO" or got_prio != priority:
        warn("sched", f"asked for SCHED_FIFO/{priority} but the thread runs {got}/{got_prio}")


def install_stop_handlers(stop: threading.Event) -> Callable[[], None]:
    """SIGTERM/SIGINT set *stop*, so the loop ends at its next iteration and sends its safe
    frames itself (no work in signal context). Returns a function that restores the old
    handlers. Shared by the controller and the emulator."""
    previous = {}

    def handler(signum: int, _frame: Any) -> None:
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        previous[sig] = signal.signal(sig, handler)

    def restore() -> None:
        for sig, h in previous.items():
            signal.signal(sig, h)

    return restore
