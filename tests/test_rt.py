"""otsm_rt.rt: each step reports what it got; refusals warn with the cause, never raise.

Most tests drive setup_realtime through a fake System (the pytest process itself must not turn
SCHED_FIFO or lock its memory); two run the real system calls in a child process.
"""

from __future__ import annotations

import errno
import gc
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from otsm_rt import rt
from otsm_rt.rt import GcGuard, RealtimeReport, System, rt_group_budget, setup_realtime

REPO = Path(__file__).resolve().parent.parent
ALL_CAPS = (1 << 41) - 1


@pytest.fixture(autouse=True)
def _restore_gc():
    enabled = gc.isenabled()
    yield
    gc.unfreeze()
    if enabled:
        gc.enable()


def cfg(**kw):
    base = dict(enabled=True, priority=80, cpus=None, mlockall=True, gc="off",
                timer_slack_ns=1)
    base.update(kw)
    return SimpleNamespace(**base)


def eperm(what="sched_setscheduler"):
    return PermissionError(errno.EPERM, f"{what}: Operation not permitted")


class FakeSystem(System):
    """Records calls; behaviour configurable per test; files live under ``root``."""

    def __init__(self, root, *, euid=1000, caps=0, rtprio=(0, 0), memlock=(65536, 65536),
                 seccomp=0, policy=os.SCHED_OTHER, cpus=(0, 1), fail=None, kconfig=None):
        super().__init__(root)
        self.euid, self.caps, self.rtprio, self.memlock = euid, caps, rtprio, memlock
        self.seccomp, self.policy, self.prio = seccomp, policy, 0
        self.cpus = set(cpus)
        self.slack = 50_000
        self.fail = fail or {}
        self.calls: list[tuple] = []
        self.locked = False
        self.kconfig = kconfig
        self.ignore_affinity = False
        self.ignore_priority = False
        status = f"Name:\tpython\nCapEff:\t{caps:016x}\nSeccomp:\t{seccomp}\nVmLck:\t0 kB\n"
        self.write("/proc/self/status", status)

    def write(self, path, text):
        p = self.root / path.lstrip("/")
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)

    def _maybe_fail(self, name):
        exc = self.fail.get(name)
        if exc is not None:
            raise exc

    def geteuid(self):
        return self.euid

    def kernel_config(self):
        return self.kconfig

    def rlimit_rtprio(self):
        return self.rtprio

    def rlimit_memlock(self):
        return self.memlock

    def sched_get_priority_range(self, policy):
        return 1, 99

    def sched_setscheduler(self, policy, priority):
        self.calls.append(("sched", policy, priority))
        self._maybe_fail("sched")
        self.policy = policy
        self.prio = priority - 1 if self.ignore_priority else priority

    def sched_getscheduler(self):
        return self.policy

    def sched_getpriority(self):
        return self.prio

    def sched_setaffinity(self, cpus):
        self.calls.append(("affinity", set(cpus)))
        self._maybe_fail("affinity")
        if not self.ignore_affinity:
            self.cpus = set(cpus)

    def sched_getaffinity(self):
        return set(self.cpus)

    def mlockall(self, flags):
        self.calls.append(("mlockall", flags))
        self._maybe_fail("mlockall")
        self.locked = True

    def vm_locked_kb(self):
        return 123_456 if self.locked else 0

    def set_timerslack(self, ns):
        self.calls.append(("slack", ns))
        self._maybe_fail("slack")
        self.slack = ns

    def get_timerslack(self):
        return self.slack

    def hold_cpu_dma_latency(self, us):
        self.calls.append(("dma", us))
        self._maybe_fail("dma")
        return 10_000 + us  # a descriptor number; nothing real is opened


@pytest.fixture
def caplog_rt(caplog):
    caplog.set_level(logging.DEBUG, logger="otsm.test.rt")
    return caplog


def log():
    return logging.getLogger("otsm.test.rt")


def lines(caplog):
    return [r.getMessage() for r in caplog.records]


def test_disabled_changes_nothing_and_says_so(tmp_path, caplog_rt):
    sys_ = FakeSystem(tmp_path, policy=os.SCHED_OTHER)
    r = setup_realtime(cfg(enabled=False, cpus=(1,)), log(), system=sys_)
    assert sys_.calls == []
    assert r.enabled is False and r.sched == "SCHED_OTHER" and r.mlockall is False
    assert r.affinity == (0, 1) and r.ok
    msgs = lines(caplog_rt)
    assert len(msgs) == 1 and "event=realtime" in msgs[0] and "disabled=true" in msgs[0]
    assert "realtime.enabled=false" in msgs[0]


def test_everything_granted(tmp_path, caplog_rt):
    sys_ = FakeSystem(tmp_path, euid=0, caps=ALL_CAPS)
    r = setup_realtime(cfg(cpus=[1], priority=70, timer_slack_ns=1), log(), system=sys_)
    assert [c[0] for c in sys_.calls] == ["affinity", "mlockall", "slack", "sched"]  # FIFO last
    assert sys_.calls[-1] == ("sched", os.SCHED_FIFO, 70)
    assert sys_.calls[1] == ("mlockall", rt.MCL_CURRENT | rt.MCL_FUTURE)
    assert r.ok and r.realtime
    assert (r.sched, r.priority, r.mlockall, r.affinity, r.timer_slack) == (
        "SCHED_FIFO", 70, True, (1,), 1)
    assert r.locked_kb == 123_456
    line = str(r)
    assert "\n" not in line
    assert "sched=SCHED_FIFO" in line and "priority=70" in line and "affinity=1" in line
    assert "mlockall=true" in line and "warnings=0" in line
    msgs = lines(caplog_rt)
    assert [m for m in msgs if "rt_step_failed" in m] == []
    assert msgs[-1].startswith("event=realtime ")
    assert caplog_rt.records[-1].levelno == logging.INFO


def test_unprivileged_sched_eperm_names_the_fix(tmp_path, caplog_rt):
    sys_ = FakeSystem(tmp_path, euid=1000, caps=0, rtprio=(0, 0), fail={"sched": eperm()})
    r = setup_realtime(cfg(priority=80, mlockall=False), log(), system=sys_)
    assert r.sched == "SCHED_OTHER" and not r.realtime and not r.ok
    (w,) = r.warnings_for("sched")
    assert "EPERM" in w and "CAP_SYS_NICE" in w and "RLIMIT_RTPRIO" in w
    assert "LimitRTPRIO" in w
    assert "CONFIG_RT_GROUP_SCHED" not in w
    failed = [m for m in lines(caplog_rt) if "event=rt_step_failed" in m]
    assert len(failed) == 1 and "step=sched" in failed[0] and "error=EPERM" in failed[0]
    assert caplog_rt.records[-1].levelno == logging.WARNING


def write_v1_cgroup(sys_: FakeSystem, runtime_us: int) -> str:
    sys_.write("/proc/self/cgroup",
               "12:memory:/system.slice/otsm.service\n"
               "4:cpu,cpuacct:/system.slice/otsm.service\n"
               "0::/system.slice/otsm.service\n")
    sys_.write("/proc/self/mountinfo",
               "25 24 0:22 / /sys/fs/cgroup/cpu,cpuacct rw,nosuid - cgroup cgroup rw,cpu,cpuacct\n"
               "26 24 0:23 / /sys/fs/cgroup/memory rw,nosuid - cgroup cgroup rw,memory\n")
    path = "/sys/fs/cgroup/cpu,cpuacct/system.slice/otsm.service/cpu.rt_runtime_us"
    sys_.write(path, f"{runtime_us}\n")
    sys_.write("/sys/fs/cgroup/cpu,cpuacct/cpu.rt_runtime_us", "950000\n")
    return path


def test_rt_group_sched_trap_as_root_cgroup_v1(tmp_path):
    sys_ = FakeSystem(tmp_path, euid=0, caps=ALL_CAPS, fail={"sched": eperm()})
    path = write_v1_cgroup(sys_, 0)
    b = rt_group_budget(sys_)
    assert b is not None and b.runtime_us == 0 and b.path == path
    assert b.cgroup == "/system.slice/otsm.service"
    r = setup_realtime(cfg(), log(), system=sys_)
    (w,) = r.warnings_for("sched")
    assert "CONFIG_RT_GROUP_SCHED" in w and "cpu.rt_runtime_us=0" in w
    assert "root" in w and path in w and "/system.slice/otsm.service" in w


def test_rt_group_sched_trap_with_cap_sys_nice_cgroup_v2(tmp_path):
    sys_ = FakeSystem(tmp_path, euid=1000, caps=1 << rt.CAP_SYS_NICE, fail={"sched": eperm()})
    sys_.write("/proc/self/cgroup", "0::/system.slice/otsm-controller@axis0.service\n")
    sys_.write("/proc/self/mountinfo",
               "24 30 0:21 / /sys/fs/cgroup rw,nosuid - cgroup2 cgroup2 rw,nsdelegate\n")
    sys_.write("/sys/fs/cgroup/system.slice/otsm-controller@axis0.service/cpu.rt_runtime_us",
               "0\n")
    r = setup_realtime(cfg(), log(), system=sys_)
    (w,) = r.warnings_for("sched")
    assert "CONFIG_RT_GROUP_SCHED" in w and "CAP_SYS_NICE" in w and "uid 1000" in w


def test_budget_present_is_not_blamed(tmp_path):
    """With a non-zero budget the trap is not the cause; the message must not claim it is."""
    sys_ = FakeSystem(tmp_path, euid=0, caps=ALL_CAPS, fail={"sched": eperm()}, kconfig="")
    write_v1_cgroup(sys_, 950_000)
    r = setup_realtime(cfg(), log(), system=sys_)
    (w,) = r.warnings_for("sched")
    assert "cpu.rt_runtime_us=0" not in w
    assert "likely" in w


def test_kernel_config_without_cgroup_file(tmp_path):
    sys_ = FakeSystem(tmp_path, euid=0, caps=ALL_CAPS, fail={"sched": eperm()},
                      kconfig="CONFIG_CGROUP_SCHED=y\nCONFIG_RT_GROUP_SCHED=y\n")
    sys_.write("/proc/self/cgroup", "0::/user.slice\n")
    assert rt_group_budget(sys_) is None
    r = setup_realtime(cfg(), log(), system=sys_)
    (w,) = r.warnings_for("sched")
    assert "CONFIG_RT_GROUP_SCHED" in w and "root cgroup" in w


def test_rlimit_rtprio_alone_is_privilege_enough(tmp_path):
    """LimitRTPRIO= without CAP_SYS_NICE permits FIFO; an EPERM then is not 'missing rights'."""
    sys_ = FakeSystem(tmp_path, euid=1000, caps=0, rtprio=(90, 90), fail={"sched": eperm()})
    write_v1_cgroup(sys_, 0)
    (w,) = setup_realtime(cfg(priority=80), log(), system=sys_).warnings_for("sched")
    assert "RLIMIT_RTPRIO=90" in w and "CONFIG_RT_GROUP_SCHED" in w


def test_rlimit_below_priority_is_not_enough(tmp_path):
    sys_ = FakeSystem(tmp_path, euid=1000, caps=0, rtprio=(50, 50), fail={"sched": eperm()})
    (w,) = setup_realtime(cfg(priority=80), log(), system=sys_).warnings_for("sched")
    assert "RLIMIT_RTPRIO >= 80" in w and "soft=50" in w


def test_seccomp_filter_is_mentioned(tmp_path):
    sys_ = FakeSystem(tmp_path, euid=0, caps=ALL_CAPS, seccomp=2, fail={"sched": eperm()},
                      kconfig="")
    (w,) = setup_realtime(cfg(), log(), system=sys_).warnings_for("sched")
    assert "seccomp" in w and "RestrictRealtime" in w


def test_enosys(tmp_path):
    sys_ = FakeSystem(tmp_path, fail={"sched": OSError(errno.ENOSYS, "nope"),
                                      "mlockall": OSError(errno.ENOSYS, "nope")})
    r = setup_realtime(cfg(), log(), system=sys_)
    assert "ENOSYS" in r.warnings_for("sched")[0]
    assert "ENOSYS" in r.warnings_for("mlockall")[0]


def test_mlockall_enomem_names_limitmemlock(tmp_path):
    sys_ = FakeSystem(tmp_path, euid=0, caps=ALL_CAPS,
                      fail={"mlockall": OSError(errno.ENOMEM, "Cannot allocate memory")})
    r = setup_realtime(cfg(), log(), system=sys_)
    assert r.mlockall is False and r.sched == "SCHED_FIFO"   # later steps still ran
    (w,) = r.warnings_for("mlockall")
    assert "ENOMEM" in w and "LimitMEMLOCK=infinity" in w and "soft=65536" in w


def test_mlockall_under_a_finite_limit_warns_about_later_allocations(tmp_path):
    sys_ = FakeSystem(tmp_path, euid=1000, caps=0, memlock=(64 << 20, 64 << 20))
    r = setup_realtime(cfg(), log(), system=sys_)
    assert r.mlockall is True
    (w,) = r.warnings_for("mlockall")
    assert f"RLIMIT_MEMLOCK={64 << 20}" in w and "LimitMEMLOCK=infinity" in w
    sys2 = FakeSystem(tmp_path / "b", euid=1000, caps=1 << rt.CAP_IPC_LOCK,
                      memlock=(64 << 20, 64 << 20))
    assert not setup_realtime(cfg(), log(), system=sys2).warnings_for("mlockall")


def test_mlockall_not_requested(tmp_path):
    sys_ = FakeSystem(tmp_path, euid=0, caps=ALL_CAPS)
    r = setup_realtime(cfg(mlockall=False), log(), system=sys_)
    assert ("mlockall", 3) not in sys_.calls and r.mlockall is False and r.ok


def test_affinity_einval(tmp_path):
    sys_ = FakeSystem(tmp_path, euid=0, caps=ALL_CAPS,
                      fail={"affinity": OSError(errno.EINVAL, "Invalid argument")})
    sys_.write("/sys/devices/system/cpu/online", "0-1\n")
    r = setup_realtime(cfg(cpus=(7,)), log(), system=sys_)
    (w,) = r.warnings_for("affinity")
    assert "EINVAL" in w and "[7]" in w and "online 0-1" in w
    assert r.affinity == (0, 1)


def test_affinity_readback_mismatch_is_a_warning(tmp_path):
    sys_ = FakeSystem(tmp_path, euid=0, caps=ALL_CAPS)
    sys_.ignore_affinity = True
    r = setup_realtime(cfg(cpus=(1,)), log(), system=sys_)
    (w,) = r.warnings_for("affinity")
    assert "asked for CPUs [1]" in w


def test_sched_readback_mismatch_is_a_warning(tmp_path):
    sys_ = FakeSystem(tmp_path, euid=0, caps=ALL_CAPS)
    sys_.ignore_priority = True
    r = setup_realtime(cfg(priority=80), log(), system=sys_)
    (w,) = r.warnings_for("sched")
    assert "SCHED_FIFO/80" in w and "SCHED_FIFO/79" in w


def test_timer_slack_failure_and_skip(tmp_path):
    sys_ = FakeSystem(tmp_path, euid=0, caps=ALL_CAPS,
                      fail={"slack": OSError(errno.EINVAL, "Invalid argument")})
    r = setup_realtime(cfg(timer_slack_ns=1), log(), system=sys_)
    assert "PR_SET_TIMERSLACK" in r.warnings_for("timer_slack")[0]
    assert r.timer_slack == 50_000
    sys2 = FakeSystem(tmp_path / "b", euid=0, caps=ALL_CAPS)
    r2 = setup_realtime(cfg(timer_slack_ns=None), log(), system=sys2)
    assert not any(c[0] == "slack" for c in sys2.calls) and r2.timer_slack == 50_000


@pytest.mark.parametrize("prio", [0, 100, -1, True, "80", 80.0])
def test_priority_out_of_range_is_not_requested(tmp_path, prio):
    sys_ = FakeSystem(tmp_path, euid=0, caps=ALL_CAPS)
    r = setup_realtime(cfg(priority=prio), log(), system=sys_)
    assert not any(c[0] == "sched" for c in sys_.calls)
    assert "outside SCHED_FIFO" in r.warnings_for("sched")[0]


def test_reset_on_fork_set_by_systemd_is_kept(tmp_path):
    flag = rt._RESET_ON_FORK
    sys_ = FakeSystem(tmp_path, euid=1000, caps=0, rtprio=(90, 90),
                      policy=os.SCHED_FIFO | flag)
    r = setup_realtime(cfg(priority=80, mlockall=False), log(), system=sys_)
    assert sys_.calls[-1] == ("sched", os.SCHED_FIFO | flag, 80)
    assert r.sched == "SCHED_FIFO" and r.ok


@pytest.mark.parametrize("bad", [[], [-1], "x", [1.5, "a"]])
def test_bad_cpus_is_a_config_error(tmp_path, bad):
    with pytest.raises(ValueError, match="realtime.cpus"):
        setup_realtime(cfg(cpus=bad), log(), system=FakeSystem(tmp_path))


def test_bad_gc_mode_is_a_config_error(tmp_path):
    with pytest.raises(ValueError, match="realtime.gc"):
        setup_realtime(cfg(gc="sometimes"), log(), system=FakeSystem(tmp_path))
    with pytest.raises(ValueError, match="realtime.gc"):
        GcGuard("never")


def test_accepts_the_real_config_dataclass(tmp_path):
    from otsm_rt.config import RealtimeConfig

    sys_ = FakeSystem(tmp_path, euid=0, caps=ALL_CAPS)
    r = setup_realtime(RealtimeConfig(priority=42, cpus=(0,), gc="off"), log(), system=sys_)
    assert (r.sched, r.priority, r.affinity) == ("SCHED_FIFO", 42, (0,))


def test_setup_applies_the_gc_policy(tmp_path):
    gc.unfreeze()
    r = setup_realtime(cfg(gc="freeze"), log(), system=FakeSystem(tmp_path, euid=0,
                                                                   caps=ALL_CAPS))
    assert r.gc == "frozen" and gc.get_freeze_count() > 0 and gc.isenabled()
    r = setup_realtime(cfg(gc="disable"), log(), system=FakeSystem(tmp_path / "b"))
    assert r.gc == "disabled" and not gc.isenabled()


# ---------------------------------------------------------------- GcGuard
def test_gcguard_freeze():
    gc.unfreeze()
    with GcGuard("freeze") as g:
        assert gc.get_freeze_count() > 0 and gc.isenabled()
        assert g.collect() >= 0
    assert gc.get_freeze_count() == 0 and gc.isenabled()


def test_gcguard_disable_restores():
    with GcGuard(SimpleNamespace(gc="disable")):
        assert not gc.isenabled() and gc.get_freeze_count() > 0
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_gcguard_disable_keeps_a_disabled_gc_disabled():
    gc.disable()
    with GcGuard("disable"):
        pass
    assert not gc.isenabled()


def test_gcguard_off_leaves_gc_alone():
    gc.unfreeze()
    with GcGuard("off"):
        assert gc.isenabled() and gc.get_freeze_count() == 0


def test_gcguard_restores_on_exception():
    with pytest.raises(RuntimeError), GcGuard("disable"):
        raise RuntimeError
    assert gc.isenabled()


# ---------------------------------------------------------------- real system calls
CHILD = r"""
import json, os, resource, sys, types
from otsm_rt.rt import setup_realtime
if len(sys.argv) > 1:
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    resource.setrlimit(resource.RLIMIT_MEMLOCK, (65536, 65536))
cfg = types.SimpleNamespace(enabled=True, priority=10, cpus=(min(os.sched_getaffinity(0)),),
                            mlockall=True, gc="freeze", timer_slack_ns=1)
r = setup_realtime(cfg, None)
print(json.dumps({"report": r.fields(), "warnings": r.warnings,
                  "policy": os.sched_getscheduler(0) & ~0x40000000,
                  "prio": os.sched_getparam(0).sched_priority,
                  "affinity": sorted(os.sched_getaffinity(0)), "str": str(r)}))
"""


def run_child(prefix=(), *args):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run([*prefix, sys.executable, "-c", CHILD, *args], capture_output=True,
                         text=True, env=env, cwd="/", timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_real_system_report_matches_the_kernel():
    """Whatever this machine permits, the report must equal what the kernel says."""
    d = run_child()
    rep = d["report"]
    names = {os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_OTHER: "SCHED_OTHER"}
    assert rep["sched"] == names.get(d["policy"], rep["sched"])
    assert rep["priority"] == d["prio"]
    assert list(rep["affinity"]) == d["affinity"]
    if rep["sched"] != "SCHED_FIFO":
        assert any(w.startswith("sched:") for w in d["warnings"])
    else:
        assert d["prio"] == 10
    if not rep["mlockall"]:
        assert any(w.startswith("mlockall:") for w in d["warnings"])
    assert rep["gc"] == "frozen"
    assert "\n" not in d["str"]


def _can_drop_to_nobody() -> bool:
    caps = System().capabilities() or 0
    return shutil.which("setpriv") is not None and bool(caps >> 6 & 1) and bool(caps >> 7 & 1)


@pytest.mark.skipif(not _can_drop_to_nobody(),
                    reason="needs setpriv and CAP_SETUID/CAP_SETGID to drop to an unprivileged "
                           "user (the plain real-system test covers unprivileged runs)")
def test_real_unprivileged_process_gets_warnings_not_a_crash():
    drop = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups",
            "--inh-caps=-all", "--bounding-set=-all"]
    d = run_child(drop, "limit")
    rep = d["report"]
    assert rep["sched"] == "SCHED_OTHER" and rep["mlockall"] is False
    sched = [w for w in d["warnings"] if w.startswith("sched:")]
    lock = [w for w in d["warnings"] if w.startswith("mlockall:")]
    assert sched and "EPERM" in sched[0] and "CAP_SYS_NICE" in sched[0]
    assert "uid 65534" in sched[0]
    assert lock and "LimitMEMLOCK" in lock[0] and "lacks CAP_IPC_LOCK" in lock[0]


def test_cpu_dma_latency_is_held_and_reported(tmp_path, monkeypatch):
    held = []
    monkeypatch.setattr(rt, "_HELD", held)
    sys_ = FakeSystem(tmp_path)
    sys_.write("/sys/devices/system/cpu/cpuidle/current_driver", "haltpoll\n")
    r = setup_realtime(cfg(cpu_dma_latency_us=0), log(), system=sys_)
    assert ("dma", 0) in sys_.calls and held == [10_000]  # kept open for the process's life
    assert r.cpu_dma_latency == "0us" and not r.warnings_for("cpu_dma_latency")
    assert "cpu_dma_latency=0us" in str(r)


def test_cpu_dma_latency_not_asked_is_not_touched(tmp_path, monkeypatch):
    monkeypatch.setattr(rt, "_HELD", [])
    sys_ = FakeSystem(tmp_path)
    r = setup_realtime(cfg(cpu_dma_latency_us=None), log(), system=sys_)
    assert not any(c[0] == "dma" for c in sys_.calls) and r.cpu_dma_latency == "off"


def test_cpu_dma_latency_without_cpuidle_is_nothing_to_hold(tmp_path, monkeypatch):
    """No cpuidle driver (the UML guest): no idle states to keep the CPU out of, no warning."""
    monkeypatch.setattr(rt, "_HELD", [])
    sys_ = FakeSystem(tmp_path, fail={"dma": FileNotFoundError(errno.ENOENT, "No such file")})
    r = setup_realtime(cfg(cpu_dma_latency_us=0), log(), system=sys_)
    assert r.cpu_dma_latency == "no-cpuidle" and not r.warnings_for("cpu_dma_latency")


@pytest.mark.parametrize("err, needle", [
    (FileNotFoundError(errno.ENOENT, "No such file"), "PrivateDevices=yes hides it"),
    (PermissionError(errno.EACCES, "Permission denied"), "otsm-cpu-latency.service"),
])
def test_cpu_dma_latency_refused_warns_with_the_fix(tmp_path, monkeypatch, err, needle):
    """A cpuidle driver in use but no device (PrivateDevices=yes) or no permission: a warning
    that says how to fix it, and the controller runs anyway."""
    monkeypatch.setattr(rt, "_HELD", [])
    sys_ = FakeSystem(tmp_path, fail={"dma": err})
    sys_.write("/sys/devices/system/cpu/cpuidle/current_driver", "intel_idle\n")
    r = setup_realtime(cfg(cpu_dma_latency_us=0), log(), system=sys_)
    assert r.cpu_dma_latency == "failed"
    (w,) = r.warnings_for("cpu_dma_latency")
    assert needle in w and errno.errorcode[err.errno] in w


@pytest.mark.skipif(not os.path.exists(rt.CPU_DMA_LATENCY) or not os.access(rt.CPU_DMA_LATENCY,
                                                                             os.W_OK),
                    reason="no writable /dev/cpu_dma_latency on this kernel")
def test_real_cpu_dma_latency_request_is_in_force_while_held_and_gone_after():
    """The kernel's PM QoS target (reading the device gives it) is the held value while a child
    holds it -- 7 us, unlikely to be anyone else's -- and back once the child has exited."""
    code = ("import os, sys, time; from otsm_rt.rt import System; fd = System()"
            ".hold_cpu_dma_latency(7); print('held', flush=True); sys.stdin.readline()")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    before = _pm_qos_target()
    child = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert child.stdout.readline().strip() == "held"
        assert _pm_qos_target() == min(before, 7)
    finally:
        child.communicate("\n", timeout=30)
    assert _pm_qos_target() == before


def _pm_qos_target() -> int:
    import struct

    with open(rt.CPU_DMA_LATENCY, "rb") as fh:
        return struct.unpack("=i", fh.read(4))[0]


def test_report_str_is_logfmt_one_line():
    r = RealtimeReport(enabled=True, sched="SCHED_FIFO", priority=80, mlockall=True,
                       affinity=(1, 3), gc="frozen", timer_slack=1,
                       warnings=["affinity: x"])
    assert str(r) == ("enabled=true sched=SCHED_FIFO priority=80 mlockall=true affinity=1,3 "
                      "gc=frozen timer_slack_ns=1 cpu_dma_latency=off warnings=1")
    assert not r.ok and r.realtime
