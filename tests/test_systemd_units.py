"""systemd units (issue #8): `systemd-analyze verify`, sandbox vs. what the code needs, network
files, and otsm-install-units.

`systemd-analyze` missing: skipped locally, a failure under CI=true.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import re
import shutil
import socket
import stat
import subprocess
from functools import cache
from pathlib import Path

import pytest
import yaml
from support.units import UNITS, one, parse_unit, svc

from otsm_rt import rt
from otsm_rt.sdnotify import Notifier
from otsm_tools.deploy import units as install_units

REPO = Path(__file__).resolve().parent.parent
SERVICES = ("otsm-controller@.service", "otsm-plant-emulator.service",
            "otsm-trace-record.service")
RT_SERVICES = ("otsm-controller@.service", "otsm-plant-emulator.service")
CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


# ---------------------------------------------------------------- helpers
def words(section: dict[str, list[str]], key: str) -> set[str]:
    """Merged list setting (an empty assignment resets, as systemd does)."""
    out: set[str] = set()
    for v in section.get(key, []):
        if v == "":
            out = set()
        out |= set(v.split())
    return out


def analyze() -> str:
    exe = shutil.which("systemd-analyze")
    if exe is None:
        msg = "systemd-analyze not found (apt-get install systemd)"
        if CI:
            pytest.fail(f"CI=true and {msg}", pytrace=False)
        pytest.skip(msg)
    return exe


@cache
def syscall_groups() -> dict[str, set[str]]:
    out = subprocess.run([analyze(), "syscall-filter"], capture_output=True, text=True,
                         check=True).stdout
    groups: dict[str, set[str]] = {}
    current = None
    for line in out.splitlines():
        if line.startswith("@"):
            current = groups.setdefault(line.split()[0], set())
        elif line.strip() and current is not None and not line.strip().startswith("#"):
            current.update(line.split())
    return groups


def expand(names: set[str]) -> set[str]:
    groups = syscall_groups()
    out: set[str] = set()
    todo = list(names)
    while todo:
        n = todo.pop()
        if n.startswith("@"):
            assert n in groups, f"unknown syscall group {n}"
            todo.extend(groups[n])
        else:
            out.add(n)
    return out


def allowed_syscalls(section: dict[str, list[str]]) -> set[str]:
    """The allow-list systemd builds from SystemCallFilter= lines (first one positive)."""
    allow: set[str] | None = None
    for v in section.get("SystemCallFilter", []):
        if v == "":
            allow = None
            continue
        neg = v.startswith("~")
        names = expand(set(v.lstrip("~").split()))
        if allow is None:
            assert not neg, "the first SystemCallFilter= must be an allow-list"
            allow = set()
        if neg:
            allow -= names
        else:
            allow |= names
    assert allow is not None, "SystemCallFilter= is not set"
    return allow


def fake_venv(d: Path) -> Path:
    for name in ("otsm-controller", "otsm-plant", "otsm-trace", "python"):
        p = d / "bin" / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("#!/bin/sh\nexit 0\n")
        p.chmod(0o755)
    return d


def run_install(*args: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = install_units.main(list(args))
    return rc, out.getvalue(), err.getvalue()


def verify(paths: list[Path]) -> subprocess.CompletedProcess:
    return subprocess.run([analyze(), "verify", "--man=no", *map(str, paths)],
                          capture_output=True, text=True, timeout=120)


@pytest.fixture
def rendered(tmp_path):
    """The units as otsm-install-units writes them, ExecStart= pointing at a fake venv."""
    root = tmp_path / "root"
    root.mkdir()
    venv = fake_venv(tmp_path / "venv")
    rc, out, err = run_install("--root", str(root), "--venv", str(venv), "--bench", "--can")
    assert rc == 0, err
    return root / "etc/systemd/system"


# ---------------------------------------------------------------- systemd-analyze verify
def test_systemd_analyze_verify_every_unit(rendered):
    targets = [rendered / "otsm-controller@axis0.service",
               rendered / "otsm-plant-emulator.service",
               rendered / "otsm-trace-record.service",
               rendered / "otsm-cpu-latency.service"]
    res = verify(targets)
    assert res.returncode == 0 and res.stderr.strip() == "" and res.stdout.strip() == "", (
        f"systemd-analyze verify:\n{res.stdout}{res.stderr}")


def test_verify_template_itself(rendered):
    res = verify([rendered / "otsm-controller@.service"])
    assert res.returncode == 0 and res.stderr.strip() == "", res.stderr


def test_verify_catches_a_broken_unit(rendered):
    """Control: the checker above fails on a typo and on a missing binary."""
    unit = rendered / "otsm-trace-record.service"
    text = unit.read_text()
    unit.write_text(text.replace("[Service]\n", "[Service]\nWatchdgoSec=2s\n", 1))
    res = verify([unit])
    assert "Unknown key" in res.stderr
    ctl = rendered / "otsm-controller@.service"
    ctl.write_text(re.sub(r"ExecStart=\S+", "ExecStart=/nonexistent/otsm-controller",
                          ctl.read_text()))
    res = verify([rendered / "otsm-controller@axis0.service"])
    assert res.returncode != 0 and "not executable" in res.stderr


# ---------------------------------------------------------------- what the code needs
def test_address_families_cover_the_code():
    n = Notifier(env={"NOTIFY_SOCKET": "/nonexistent/notify"})
    sd_family = socket.AddressFamily(n._sock.family).name      # what sdnotify really opens
    n.close()
    can_src = Path(importlib.import_module("can.interfaces.socketcan.socketcan").__file__)
    assert re.search(r"\b[AP]F_CAN\b", can_src.read_text())    # python-can socketcan -> AF_CAN
    need = {sd_family, "AF_CAN", "AF_NETLINK"}
    assert sd_family == "AF_UNIX"
    for name in SERVICES:
        fams = words(svc(name), "RestrictAddressFamilies")
        assert not any(f.startswith("~") for f in fams), f"{name}: must be an allow-list"
        assert need <= fams, f"{name}: RestrictAddressFamilies lacks {need - fams}"
        assert not fams & {"AF_INET", "AF_INET6", "AF_PACKET"}, f"{name}: no IP needed"


CAP_NAMES = {14: "CAP_IPC_LOCK", 23: "CAP_SYS_NICE"}


def test_capabilities_are_exactly_what_rt_setup_needs():
    need = {CAP_NAMES[rt.CAP_SYS_NICE], CAP_NAMES[rt.CAP_IPC_LOCK]}
    for name in RT_SERVICES:
        s = svc(name)
        assert words(s, "CapabilityBoundingSet") == need, name
        assert words(s, "AmbientCapabilities") == need, name
        assert one(s, "NoNewPrivileges") == "yes"
    trace = svc("otsm-trace-record.service")
    assert words(trace, "CapabilityBoundingSet") == set()
    assert words(trace, "AmbientCapabilities") == set()


def test_syscall_filter_keeps_what_the_rt_loop_calls():
    need = {
        "sched_setscheduler", "sched_getscheduler", "sched_getparam", "sched_setaffinity",
        "sched_getaffinity", "mlockall", "prctl", "clock_nanosleep", "clock_gettime",
        "socket", "bind", "sendto", "sendmsg", "recvmsg", "recvfrom", "setsockopt", "ioctl",
        "poll", "select", "epoll_wait", "futex", "mmap", "prlimit64", "rt_sigaction",
    }
    for name in SERVICES:
        s = svc(name)
        allowed = allowed_syscalls(s)
        want = need if name in RT_SERVICES else need - {"sched_setscheduler", "mlockall"}
        assert want <= allowed, f"{name}: SystemCallFilter= blocks {sorted(want - allowed)}"
        assert one(s, "SystemCallErrorNumber") == "EPERM"   # refused -> warning, not SIGSYS


def test_real_time_settings():
    for name in RT_SERVICES:
        s = svc(name)
        assert one(s, "CPUSchedulingPolicy") == "fifo"
        prio = int(one(s, "CPUSchedulingPriority"))
        assert 1 <= prio <= int(one(s, "LimitRTPRIO")) <= 99
        assert one(s, "LimitMEMLOCK") == "infinity"
        assert s.get("RestrictRealtime", ["no"])[-1] == "no"        # it forbids SCHED_FIFO
        assert s.get("MemoryDenyWriteExecute", ["no"])[-1] == "no"  # ctypes/libffi needs W+X
    assert one(svc("otsm-trace-record.service"), "RestrictRealtime") == "yes"


@pytest.mark.parametrize(("unit", "config"), [
    ("otsm-controller@.service", "controller.yaml"),
    ("otsm-plant-emulator.service", "plant.yaml"),
])
def test_unit_priority_matches_the_shipped_config(unit, config):
    """The daemon re-applies realtime.priority; the unit must not promise a different one."""
    data = yaml.safe_load((REPO / "config" / config).read_text())
    prio = int(one(svc(unit), "CPUSchedulingPriority"))
    assert data["realtime"]["priority"] == prio
    assert data["realtime"]["priority"] <= int(one(svc(unit), "LimitRTPRIO"))


def test_sandbox_and_lifecycle():
    for name in SERVICES:
        s = svc(name)
        assert one(s, "DynamicUser") == "yes" or "User" in s
        assert one(s, "ProtectSystem") == "strict"
        assert one(s, "ProtectHome") in ("yes", "read-only", "tmpfs")
        assert one(s, "PrivateTmp") == "yes"
        assert one(s, "Restart") == "on-failure"
        assert "2" in words(s, "RestartPreventExitStatus")   # exit 2 = bad config
    for name in RT_SERVICES:  # both daemons send READY=1 and WATCHDOG=1 (otsm_rt.sdnotify)
        s = svc(name)
        assert one(s, "Type") == "notify", name
        assert one(s, "NotifyAccess") == "main", name
        m = re.fullmatch(r"(\d+(?:\.\d+)?)(ms|s|min)?", one(s, "WatchdogSec"))
        assert m and float(m.group(1)) > 0, name


def test_exec_lines():
    ctl = one(svc("otsm-controller@.service"), "ExecStart")
    # NotifyAccess=main: the daemon must be the main process, not a shell wrapping it.
    assert ctl.split()[0] == f"{install_units.DEFAULT_VENV}/bin/otsm-controller"
    assert "--config /etc/otsm/%i.yaml" in ctl
    plant = one(svc("otsm-plant-emulator.service"), "ExecStart").split()
    assert plant[0] == f"{install_units.DEFAULT_VENV}/bin/otsm-plant"
    assert {"--config", "--scenario", "--channel"} <= set(plant)
    trace_svc = svc("otsm-trace-record.service")
    trace = one(trace_svc, "ExecStart")
    assert "exec " + install_units.DEFAULT_VENV + "/bin/otsm-trace record" in trace
    assert '--out "$$STATE_DIRECTORY/' in trace and "--channel" in trace
    # Nothing on a fresh system names the python-can interface: the unit must (issue #18).
    assert '--interface "$$OTSM_INTERFACE"' in trace
    env = dict(kv.split("=", 1) for v in trace_svc["Environment"] for kv in v.split())
    assert env["OTSM_INTERFACE"] == "socketcan" and env["OTSM_CHANNEL"] == "vcan0"
    assert one(trace_svc, "StateDirectory") == "otsm-trace"


def test_default_scenario_exists():
    env = dict(kv.split("=", 1) for v in svc("otsm-plant-emulator.service")["Environment"]
               for kv in v.split())
    assert (REPO / "config" / "scenarios" / f"{env['OTSM_SCENARIO']}.yaml").is_file()
    assert env["OTSM_CHANNEL"] == "vcan0"


@pytest.mark.parametrize(("module", "argv"), [
    ("otsm_rt.cli", ["--config", "/etc/otsm/axis0.yaml", "--channel", "can0",
                            "--interface", "socketcan"]),
    ("plant_emulator.cli", ["--config", "/etc/otsm/plant.yaml", "--scenario", "friction",
                            "--channel", "vcan0"]),
    ("otsm_tools.trace.cli", ["record", "--interface", "socketcan", "--channel", "vcan0",
                              "--out", "/x/trace.mcap"]),
])
def test_the_clis_accept_the_command_lines_the_units_run(module, argv):
    """Parse the units' ExecStart= arguments with each CLI's real argparse parser."""
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if CI:
            raise
        pytest.skip(f"{module} not written yet ({exc})")
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            mod.build_parser().parse_args(argv)
        except SystemExit as exc:
            pytest.fail(f"{module} rejects {argv}: {err.getvalue().strip()} (exit {exc.code})")


# ---------------------------------------------------------------- networkd / modules-load
KNOWN_KEYS = {
    "80-vcan0.netdev": {"NetDev": {"Name", "Kind", "Description", "MTUBytes"}},
    "80-vcan0.network": {"Match": {"Name"}, "Link": {"ActivationPolicy", "RequiredForOnline"}},
    "80-can0.network.example": {
        "Match": {"Name"}, "Link": {"RequiredForOnline", "ActivationPolicy"},
        "CAN": {"BitRate", "SamplePoint", "RestartSec", "BusErrorReporting", "Termination",
                "TripleSampling", "ListenOnly", "DataBitRate", "FDMode"}},
    "80-can.link": {"Match": {"OriginalName", "Type", "Driver"},
                    "Link": {"TransmitQueueLength"}},
}


@pytest.mark.parametrize("name", sorted(KNOWN_KEYS))
def test_network_files_use_known_keys(name):
    parsed = parse_unit(UNITS / name)
    known = KNOWN_KEYS[name]
    assert set(parsed) <= set(known), f"{name}: unexpected sections {set(parsed) - set(known)}"
    for section, keys in parsed.items():
        assert set(keys) <= known[section], f"{name} [{section}]: {set(keys) - known[section]}"


def test_vcan_files_agree():
    netdev = parse_unit(UNITS / "80-vcan0.netdev")["NetDev"]
    network = parse_unit(UNITS / "80-vcan0.network")
    assert one(netdev, "Kind") == "vcan"
    assert one(netdev, "Name") == one(network["Match"], "Name") == "vcan0"
    assert one(network["Link"], "ActivationPolicy") in ("up", "always-up")
    assert one(network["Link"], "RequiredForOnline") == "no"
    ctl = yaml.safe_load((REPO / "config" / "controller.yaml").read_text())
    assert ctl["bus"]["channel"] == one(netdev, "Name")
    mods = [ln.strip() for ln in (UNITS / "modules-load.d/otsm-vcan.conf").read_text().splitlines()
            if ln.strip() and not ln.lstrip().startswith(("#", ";"))]
    assert {"vcan", "can_raw"} <= set(mods)


def test_can0_example():
    p = parse_unit(UNITS / "80-can0.network.example")
    can = p["CAN"]
    assert re.fullmatch(r"\d+(\.\d+)?[KM]?", one(can, "BitRate"))
    m = re.fullmatch(r"(\d+)(ms|s)", one(can, "RestartSec"))
    assert m and int(m.group(1)) > 0   # restart-ms set: bus-off recovers
    assert one(p["Match"], "Name") == "can0"


def test_txqueuelen_link():
    p = parse_unit(UNITS / "80-can.link")
    assert 100 <= int(one(p["Link"], "TransmitQueueLength")) <= 4294967294
    assert one(p["Match"], "OriginalName").startswith("can")


# ---------------------------------------------------------------- otsm-install-units
def test_dry_run_changes_nothing(tmp_path):
    rc, out, err = run_install("--root", str(tmp_path), "--bench", "--dry-run")
    assert rc == 0
    assert list(tmp_path.iterdir()) == []
    assert "would install" in out and "otsm-controller@.service" in out
    assert "systemctl daemon-reload" in out
    assert "systemctl enable --now otsm-controller@axis0" in out
    assert "journalctl -u otsm-controller@axis0" in out


def test_install_layout_modes_and_venv(tmp_path):
    root = tmp_path / "root"
    venv = "/opt/otsm-test-venv"
    fake_venv(root / venv.lstrip("/"))
    rc, out, err = run_install("--root", str(root), "--venv", venv, "--bench")
    assert rc == 0, err
    assert err == ""  # the venv exists under the root: no warning
    for name in SERVICES:
        p = root / "etc/systemd/system" / name
        text = p.read_text()
        assert install_units.DEFAULT_VENV not in text and f"{venv}/bin/" in text
        assert stat.S_IMODE(p.stat().st_mode) == 0o644
    for dst, src in (("etc/systemd/network/80-vcan0.netdev", "80-vcan0.netdev"),
                     ("etc/systemd/network/80-vcan0.network", "80-vcan0.network"),
                     ("etc/modules-load.d/otsm-vcan.conf", "modules-load.d/otsm-vcan.conf")):
        assert (root / dst).read_bytes() == (UNITS / src).read_bytes()
    cfg = root / "etc/otsm/axis0.yaml"
    assert cfg.read_bytes() == (REPO / "config/controller.yaml").read_bytes()
    assert stat.S_IMODE(cfg.stat().st_mode) == 0o644   # readable by the DynamicUser
    assert (root / "etc/otsm/plant.yaml").is_file()
    assert not (root / "etc/systemd/network/80-can.link").exists()   # only with --can
    assert "systemctl enable --now otsm-plant-emulator" in out


def test_without_bench_no_network_files(tmp_path):
    rc, out, _ = run_install("--root", str(tmp_path))
    assert rc == 0
    assert not (tmp_path / "etc/systemd/network").exists()
    assert not (tmp_path / "etc/otsm/plant.yaml").exists()
    assert (tmp_path / "etc/otsm/axis0.yaml").is_file()


def test_rerun_keeps_config_and_updates_units(tmp_path):
    assert run_install("--root", str(tmp_path))[0] == 0
    cfg = tmp_path / "etc/otsm/axis0.yaml"
    cfg.write_text("# edited by the operator\n")
    unit = tmp_path / "etc/systemd/system/otsm-trace-record.service"
    unit.write_text("stale\n")
    rc, out, _ = run_install("--root", str(tmp_path))
    assert rc == 0
    assert cfg.read_text() == "# edited by the operator\n"
    assert re.search(r"^keep\s+\S+axis0\.yaml", out, re.M)
    assert re.search(r"^update\s+\S+otsm-trace-record\.service", out, re.M)
    assert re.search(r"^unchanged\s+\S+otsm-controller@\.service", out, re.M)
    assert unit.read_text() != "stale\n"


def test_axis_and_prefix(tmp_path):
    rc, out, _ = run_install("--root", str(tmp_path), "--axis", "axis3",
                             "--prefix", "/usr/local/lib/systemd/system")
    assert rc == 0
    assert (tmp_path / "usr/local/lib/systemd/system/otsm-controller@.service").is_file()
    assert (tmp_path / "etc/otsm/axis3.yaml").is_file()
    assert "systemctl enable --now otsm-controller@axis3" in out


def test_can_with_bitrate(tmp_path):
    rc, _, err = run_install("--root", str(tmp_path), "--can", "--bitrate", "500K")
    assert rc == 0, err
    net = parse_unit(tmp_path / "etc/systemd/network/80-can0.network")
    assert one(net["CAN"], "BitRate") == "500000"
    assert (tmp_path / "etc/systemd/network/80-can.link").is_file()


def test_missing_venv_warns(tmp_path):
    rc, _, err = run_install("--root", str(tmp_path), "--venv", "/opt/elsewhere")
    assert rc == 0
    assert "/opt/elsewhere/bin/otsm-controller does not exist" in err


def test_venv_under_home_warns(tmp_path):
    rc, _, err = run_install("--root", str(tmp_path), "--venv", "/home/me/venv", "--dry-run")
    assert rc == 0 and "ProtectHome" in err


@pytest.mark.parametrize(("args", "msg"), [
    (["--venv", "relative/venv"], "--venv: must be an absolute path"),
    (["--venv", "/opt/my venv"], "whitespace"),
    (["--prefix", "etc/systemd"], "--prefix: must be an absolute path"),
    (["--axis", "a/b"], "--axis"),
    (["--can", "--bitrate", "fast"], "--bitrate"),
    (["--bitrate", "500K"], "--bitrate needs --can"),
])
def test_bad_input_exits_2_naming_the_option(tmp_path, args, msg):
    rc, _, err = run_install("--root", str(tmp_path), *args)
    assert rc == 2 and msg in err
    assert list(tmp_path.iterdir()) == []


def test_missing_config_source_exits_2_naming_the_file(tmp_path):
    empty = tmp_path / "cfg"
    empty.mkdir()
    root = tmp_path / "root"
    root.mkdir()
    rc, _, err = run_install("--root", str(root), "--config-source", str(empty))
    assert rc == 2 and f"{empty}/controller.yaml: not found" in err
    assert list(root.iterdir()) == []


def test_unwritable_target_exits_1(tmp_path):
    (tmp_path / "etc").write_text("a file where a directory should be\n")
    rc, _, err = run_install("--root", str(tmp_path))
    assert rc == 1 and "cannot write" in err


def test_root_must_exist(tmp_path):
    rc, _, err = run_install("--root", str(tmp_path / "nope"))
    assert rc == 2 and "--root" in err


def test_axes_installs_one_config_per_axis_with_its_node_id(tmp_path):
    from otsm_rt.config import load_controller_config

    rc, out, err = run_install("--root", str(tmp_path), "--axes", "3")
    assert rc == 0, err
    shipped = (REPO / "config/controller.yaml").read_text()
    for k in range(3):
        cfg = tmp_path / f"etc/otsm/axis{k}.yaml"
        assert load_controller_config(cfg).node_id == k
        # only the node id differs from the shipped file: its comments stay
        assert cfg.read_text() == shipped.replace("  node_id: 0", f"  node_id: {k}")
    assert not (tmp_path / "etc/otsm/axis3.yaml").exists()
    assert ("systemctl enable --now otsm-controller@axis0 otsm-controller@axis1 "
            "otsm-controller@axis2") in out
    # the one template unit serves every instance: installed once, unchanged
    assert ((tmp_path / "etc/systemd/system/otsm-controller@.service").read_text().count(
        "/etc/otsm/%i.yaml") >= 1)


def test_axes_dry_run_and_bad_counts(tmp_path):
    rc, out, _ = run_install("--root", str(tmp_path), "--axes", "2", "--bench", "--dry-run")
    assert rc == 0 and list(tmp_path.iterdir()) == []
    assert "axis1.yaml" in out and "axis2.yaml" not in out
    rc, _, err = run_install("--root", str(tmp_path), "--axes", "2", "--bench")
    assert rc == 0 and "emulates one axis" in err
    for bad in (["--axes", "0"], ["--axes", "65"], ["--axes", "2", "--axis", "x"]):
        rc, _, err = run_install("--root", str(tmp_path / "none"), *bad)
        assert rc == 2 and "--ax" in err, (bad, err)


# ---------------------------------------------------------------- PM QoS holder
def test_cpu_latency_unit_holds_the_request_as_root_with_nothing_else():
    """otsm-cpu-latency.service: root for the device's mode only -- no capabilities, no
    network, the one device -- skipped where the kernel has none, gone when nobody wants it."""
    s = svc("otsm-cpu-latency.service")
    assert one(s, "ExecStart").split() == [f"{install_units.DEFAULT_VENV}/bin/python", "-m",
                                           "otsm_rt.pmqos", "--us", "0"]
    assert "User" not in s and "DynamicUser" not in s           # root: the device is 0600 root
    assert words(s, "CapabilityBoundingSet") == set()
    assert one(s, "NoNewPrivileges") == "yes" and one(s, "PrivateNetwork") == "yes"
    assert one(s, "PrivateDevices") == "yes"
    assert one(s, "BindPaths") == "/dev/cpu_dma_latency"
    assert one(s, "DeviceAllow") == "/dev/cpu_dma_latency w"
    unit = parse_unit(UNITS / "otsm-cpu-latency.service")["Unit"]
    assert one(unit, "ConditionPathExists") == "/dev/cpu_dma_latency"
    assert one(unit, "StopWhenUnneeded") == "yes" and one(s, "Type") == "notify"
    assert one(s, "RestrictRealtime") == "yes"


@pytest.mark.parametrize("unit", RT_SERVICES)
def test_axis_units_leave_pm_qos_to_the_holder(unit):
    """A DynamicUser cannot open the root-only device: each RT unit wants the holder, starts
    after it and tells its daemon not to try (no warning on every start)."""
    u = parse_unit(UNITS / unit)["Unit"]
    assert "otsm-cpu-latency.service" in words(u, "Wants")
    assert "otsm-cpu-latency.service" in words(u, "After")
    assert "--set realtime.cpu_dma_latency_us=null" in one(svc(unit), "ExecStart")
