"""The shipped units under a real systemd (issue #18): one boot of the systemd guest, then one
test per property of what it showed.

Why: `systemd-analyze verify` (test_systemd_units.py) only proves the units parse. A target runs
them under systemd as PID 1, so this boots exactly that (tools/testbed/systemd_guest.py: Debian
bookworm image, systemd 252, Debian's UML kernel), installs the checkout into /opt/otsm/venv,
and runs tools/testbed/systemd_checks.py there, which drives the units as a deployer would and
records what systemd, the journal and the bus showed. The tests below judge that record; a
failure names the property. Behaviour only: the guest's timing means nothing.

Marked ``systemd_guest`` (tools/run-tests stage 4; alone: ``pytest -m systemd_guest``). Without
user-mode-linux, debootstrap or root they skip locally and fail under CI=true.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import sys
from pathlib import Path
from typing import Any

import pytest
from support.units import one, parse_unit, svc

from otsm_rt import log as olog
from otsm_rt import rt
from otsm_tools.testbed import systemd_checks, systemd_guest

pytestmark = pytest.mark.systemd_guest

REPO = Path(__file__).resolve().parent.parent
IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
UNITS = (systemd_checks.RECORDER, systemd_checks.EMULATOR, systemd_checks.CONTROLLER)
SCHED_FIFO = os.SCHED_FIFO
SCHED_RESET_ON_FORK = 0x40000000


@pytest.fixture(scope="module")
def guest(tmp_path_factory) -> dict[str, Any]:
    """One boot for the whole module: the checks' JSON record."""
    reason = systemd_guest.host_reason()
    if reason is not None:
        if IN_CI:
            pytest.fail(f"CI=true and the systemd guest cannot run: {reason}", pytrace=False)
        pytest.skip(f"no systemd guest here: {reason}")
    share = tmp_path_factory.mktemp("systemd-guest")
    shutil.copy(systemd_checks.__file__, share / "systemd_checks.py")

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    res = systemd_guest.run(
        [f"{systemd_guest.GUEST_VENV}/bin/python", "systemd_checks.py", "--out", "results.json"],
        share=str(share), checkout=str(REPO), log=log)
    log(f"systemd-guest: wheels {res.wheels_s:.1f} s, image {res.image_s:.1f} s"
        f"{' (built)' if res.built else ' (cached)'}, restore {res.restore_s:.1f} s, "
        f"boot->tests->poweroff {res.boot_to_poweroff_s:.1f} s")
    out = share / "results.json"
    tail = "\n".join(res.guest.log_tail[-30:]) if res.guest else ""
    assert res.returncode == 0 and out.is_file(), (
        f"the guest run failed (exit {res.returncode}); console:\n{tail}")
    results = json.loads(out.read_text())
    results["_harness"] = {"run_dir": res.run_dir, "share": sorted(p.name for p in share.iterdir()),
                           "processes": _processes_naming(res.run_dir)}
    return results


def _processes_naming(text: str) -> list[str]:
    """Live processes whose command line mentions *text* (the guest's UML processes do)."""
    out = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if text in cmdline:
            out.append(cmdline[:200])
    return out


def step(guest: dict[str, Any], name: str) -> dict[str, Any]:
    """One step's record; a step that raised in the guest fails the test with its traceback."""
    assert name in guest, f"the guest run has no {name!r} step (it stopped early)"
    res = guest[name]
    assert "error" not in res, f"step {name} raised in the guest:\n{res['error']}"
    return res


_SPAN = {"us": 1, "usec": 1, "ms": 1000, "msec": 1000, "s": 10**6, "sec": 10**6, "": 10**6,
         "m": 60 * 10**6, "min": 60 * 10**6, "h": 3600 * 10**6, "hr": 3600 * 10**6}


def timespan_us(text: str) -> int:
    """A systemd time span ("2s", "500ms", "1min 30s", bare seconds) in microseconds."""
    parts = re.findall(r"([0-9.]+)\s*([a-z]*)", text.strip())
    assert parts and "".join(n + u for n, u in parts) == re.sub(r"\s", "", text), text
    return round(sum(float(n) * _SPAN[u] for n, u in parts))


def events(lines: list[str]) -> list[dict[str, str]]:
    return [olog.parse_fields(line) for line in lines if "event=" in line]


# ----------------------------------------------------------------------------- the harness


def test_harness_powers_off_and_leaves_nothing_behind(guest):
    harness = guest["_harness"]
    assert harness["run_dir"] and not os.path.exists(harness["run_dir"])  # image, COW, UML files
    assert harness["processes"] == []  # UML and its helpers are gone
    # The share keeps what the caller put there and the results; the run's files are removed.
    assert harness["share"] == ["results.json", "systemd_checks.py"]
    assert guest["rt_group_sched"]["step_s"] >= 0 and guest["finished"] >= guest["started"]


def test_debian_mirror_is_read_from_both_apt_source_formats(tmp_path, monkeypatch):
    monkeypatch.delenv(systemd_guest.ENV_MIRROR, raising=False)
    deb822 = tmp_path / "debian.sources"
    deb822.write_text("Types: deb\nURIs: http://mirror.invalid/security\n"
                      f"Suites: {systemd_guest.SUITE}-security\nComponents: main\n\n"
                      "Types: deb deb-src\nURIs: http://mirror.invalid/debian\n"
                      f"Suites: {systemd_guest.SUITE} {systemd_guest.SUITE}-updates\n")
    assert systemd_guest.debian_mirror([str(deb822)]) == "http://mirror.invalid/debian"
    one_line = tmp_path / "sources.list"
    one_line.write_text("# deb http://commented.invalid/debian bookworm main\n"
                        f"deb [arch=amd64] http://other.invalid/debian {systemd_guest.SUITE} main\n")
    assert systemd_guest.debian_mirror([str(one_line)]) == "http://other.invalid/debian"
    with pytest.raises(systemd_guest.ImageError, match="no Debian"):
        systemd_guest.debian_mirror([str(tmp_path / "missing.list")])
    monkeypatch.setenv(systemd_guest.ENV_MIRROR, "http://env.invalid/debian")
    assert systemd_guest.debian_mirror([str(deb822)]) == "http://env.invalid/debian"


def test_image_key_follows_packages_kernel_and_wheels(monkeypatch):
    wheels = [Path("numpy-2.0-cp311.whl"), Path("pyyaml-6.0-cp311.whl")]
    key = systemd_guest.image_key("6.1.0", wheels)
    assert key == systemd_guest.image_key("6.1.0", list(reversed(wheels)))
    assert key != systemd_guest.image_key("6.1.1", wheels)
    assert key != systemd_guest.image_key("6.1.0", wheels[:1])
    monkeypatch.setattr(systemd_guest, "PACKAGES", (*systemd_guest.PACKAGES, "strace"))
    assert key != systemd_guest.image_key("6.1.0", wheels)


# ----------------------------------------------------------------------------- boot, install


def test_systemd_boots_as_pid1_to_running_with_no_failed_unit(guest):
    boot = step(guest, "boot")
    assert boot["pid1"] == "systemd"
    assert boot["is_system_running"] == "running"
    assert boot["failed_units"] == []
    assert "cpu" in boot["cgroup_controllers"]  # cgroup2 with the cpu controller available
    assert boot["pip_check"] == 0  # the installed checkout has every dependency


def test_install_units_bench_installs_units_network_files_and_configs(guest):
    inst = step(guest, "install")
    for key in ("install_units", "modules_load", "daemon_reload", "networkd"):
        assert inst[key]["rc"] == 0, f"{inst[key]['cmd']}: {inst[key]['err']}"
    assert all(inst["files"].values()), inst["files"]
    assert {"can", "can_raw", "vcan"} <= set(inst["lsmod"])  # modules-load.d/otsm-vcan.conf


def test_networkd_creates_vcan0_from_the_shipped_netdev(guest):
    vcan = step(guest, "vcan0")
    netdev = one(parse_unit(REPO / "systemd" / "80-vcan0.netdev")["NetDev"], "Name")
    assert netdev == systemd_checks.CHANNEL
    assert vcan["up"] and vcan["type"] == "280"  # ARPHRD_CAN
    assert vcan["networkd_link"]["NETWORK_FILE"] == "/etc/systemd/network/80-vcan0.network"
    assert vcan["networkd_link"]["ADMIN_STATE"] == "configured"
    assert re.search(r"Kind: vcan", vcan["networkctl"])


# ----------------------------------------------------------------------------- the units


@pytest.mark.parametrize("unit", UNITS)
def test_each_unit_reaches_active_with_ready_and_status(guest, unit):
    res = step(guest, "start")[unit]
    assert res["start"]["rc"] == 0, res["start"]["err"]
    props = res["props"]
    assert (props["ActiveState"], props["SubState"]) == ("active", "running"), props
    # Type=notify is active only after READY=1; the recorder (Type=simple) sends READY=1 and
    # STATUS= in one datagram, so its status text proves both arrived.
    assert props["Type"] == ("simple" if unit == systemd_checks.RECORDER else "notify")
    assert props["StatusText"], f"{unit}: no STATUS= received"
    assert props["NRestarts"] == "0"


def test_pm_qos_holder_is_pulled_in_and_skipped_without_the_device(guest):
    """The RT units want otsm-cpu-latency.service; this guest's kernel has no PM QoS device, so
    its condition skips it (no failed unit) and the axes run all the same."""
    res = step(guest, "start")
    pm = res[systemd_checks.PM_QOS]
    assert pm["device"] is False  # UML: no cpuidle, no /dev/cpu_dma_latency
    assert pm["props"]["LoadState"] == "loaded"
    assert (pm["props"]["ActiveState"], pm["props"]["ConditionResult"]) == ("inactive", "no")
    assert res[systemd_checks.CONTROLLER]["props"]["ActiveState"] == "active"


def test_recorder_starts_on_a_fresh_system(guest):
    """The bug of issue #18: ExecStart= had no --interface and exited 2 on a fresh system."""
    res = step(guest, "start")[systemd_checks.RECORDER]
    assert res["props"]["StatusText"].startswith(f"recording {systemd_checks.CHANNEL} -> ")
    journal = "\n".join(step(guest, "recorder")["journal"])
    assert "no CAN interface configured" not in journal


@pytest.mark.parametrize("unit", [systemd_checks.EMULATOR, systemd_checks.CONTROLLER])
def test_rt_units_run_sched_fifo_at_the_units_priority(guest, unit):
    res = step(guest, "start")[unit]
    template = "otsm-controller@.service" if "@" in unit else unit
    assert res["sched"]["policy"] == SCHED_FIFO | SCHED_RESET_ON_FORK
    assert res["sched"]["priority"] == int(one(svc(template), "CPUSchedulingPriority"))
    rec = step(guest, "start")[systemd_checks.RECORDER]
    assert rec["sched"]["policy"] == os.SCHED_OTHER


def test_frames_flow_on_vcan0_and_the_controller_commands_force(guest):
    fr = step(guest, "frames")
    for mtype in ("ENCODER", "FORCE_COMMAND", "CONTROLLER_STATUS", "EMULATOR_STATUS",
                  "EMULATOR_DEBUG"):
        assert fr["counts"].get(f"0:{mtype}", 0) > 0, f"no {mtype} frames: {fr['counts']}"
    assert not [k for k in fr["counts"] if k.endswith(":undecodable")], fr["counts"]
    assert fr["state_after"] == "ACTIVE", fr["enable_states"]
    assert fr["commands_nonzero"] > 0 and fr["applied_nonzero"] > 0


# ----------------------------------------------------------------------------- watchdog


def test_watchdog_kills_and_restarts_a_stalled_controller(guest):
    wd = step(guest, "watchdog")
    limit = wd["before"]["WatchdogUSec"]
    # The limit systemd enforces is the one in the shipped unit (read there, not assumed).
    assert timespan_us(limit) == timespan_us(one(svc("otsm-controller@.service"), "WatchdogSec"))
    journal = "\n".join(wd["journal"])
    assert f"Watchdog timeout (limit {limit})!" in journal
    assert "status=6/ABRT" in journal  # WatchdogSignal= default: SIGABRT
    assert wd["restarted"], wd["after"]
    after = wd["after"]
    assert int(after["NRestarts"]) >= 1
    assert after["MainPID"] != wd["before"]["MainPID"]
    assert (after["ActiveState"], after["SubState"]) == ("active", "running")
    assert after["StatusText"]  # the new process said READY=1 (Type=notify) with a status


def test_emulator_applies_zero_force_while_the_controller_is_stalled(guest):
    wd = step(guest, "watchdog")
    assert wd["applied_nonzero_before"] > 0, "the controller was not commanding force before"
    stall = wd["stall"]
    assert stall["controller_frames_in_stall"] == 0  # SIGSTOP really silenced it
    assert stall["command_timeout_flagged"], stall
    assert stall["applied_after_flag_frames"] > 0
    assert stall["applied_after_flag"] == [0.0]


# ----------------------------------------------------------------------------- stop, journal


def test_systemctl_stop_leaves_the_safe_command_last_on_the_wire(guest):
    st = step(guest, "stop")
    assert st["state_before_stop"] == "ACTIVE" and st["commands_nonzero_before"] > 0, st
    assert st["systemctl_stop"]["rc"] == 0
    assert st["last_command"] == {"force": 0.0, "safe": True, "fault": False}
    assert st["last_status_state"] == "STOPPED"
    after = st["after"]
    assert (after["ActiveState"], after["Result"]) == ("inactive", "success")
    evs = {e["event"] for e in events(st["daemon_journal"])}
    assert {"stop_requested", "stopped", "stats"} <= evs


def test_journal_holds_the_daemons_structured_lines(guest):
    daemon = step(guest, "journal")["daemon"]
    lines = [e for e in daemon if "event=" in e["msg"]]
    evs = [olog.parse_fields(e["msg"]) for e in lines]
    names = {e.get("event") for e in evs}
    assert {"bus_open", "realtime", "sd_notify", "running", "state", "stopped", "stats"} <= names
    prio = int(one(svc("otsm-controller@.service"), "CPUSchedulingPriority"))
    rt_line = next(e for e in evs if e.get("event") == "realtime")
    assert (rt_line["sched"], rt_line["priority"], rt_line["mlockall"]) == (
        "SCHED_FIFO", str(prio), "true")
    for e in lines:
        # journald took the "<N>" prefix as the priority and stamps the time itself.
        assert not re.match(r"<\d>|\d{4}-\d\d-\d\d", e["msg"]), e["msg"]
        assert e["prio"] in ("3", "4", "6"), e  # err, warning, info
    assert {e["prio"] for e in lines if "event=fault " in e["msg"]} <= {"4"}
    assert {e["prio"] for e in lines if "event=running " in e["msg"]} == {"6"}


def test_recorder_mcap_is_complete(guest):
    rec = step(guest, "recorder")
    assert rec["stop"]["rc"] == 0
    assert (rec["after"]["ActiveState"], rec["after"]["Result"]) == ("inactive", "success")
    assert len(rec["files"]) == 1 and rec["files"][0].startswith("/var/lib/private/otsm-trace/")
    status = rec["status"]
    assert status["complete"] and status["footer"] and not status["truncated"], status
    assert rec["summary"]["chunk_indexes"] > 0 and rec["summary"]["messages"] > 0
    assert {"recording", "recording_end"} <= set(rec["metadata"])
    for mtype in ("ENCODER", "FORCE_COMMAND", "CONTROLLER_STATUS", "EMULATOR_STATUS"):
        assert rec["counts"].get(f"0:{mtype}", 0) > 0, rec["counts"]
    assert rec["last_command"] == {"force": 0.0, "safe": True}  # it saw the stop's command
    assert rec["mode"] == "0o640"  # UMask=0027: not world-readable


# ----------------------------------------------------------------------------- hardening


def _caps(*bits: int) -> str:
    return f"{sum(1 << b for b in bits):016x}"


def test_sandbox_identity_and_capabilities(guest):
    probe = step(guest, "hardening")["probe"]
    assert probe["uid"] != 0 and probe["euid"] != 0  # DynamicUser=yes
    want = _caps(rt.CAP_SYS_NICE, rt.CAP_IPC_LOCK)
    assert {probe[k] for k in ("CapEff", "CapPrm", "CapBnd", "CapAmb")} == {want}
    assert probe["NoNewPrivs"] == "1"
    assert probe["Seccomp"] == "2"  # a seccomp filter is active
    assert probe["sched_policy"] == SCHED_FIFO | SCHED_RESET_ON_FORK
    assert probe["sched_fifo"] == "ok" and probe["mlockall"] == "ok"  # what the RT setup needs


def test_sandbox_refuses_ip_and_allows_can(guest):
    sock = step(guest, "hardening")["probe"]["socket"]
    assert {sock[f] for f in ("AF_INET", "AF_INET6", "AF_PACKET")} == {"EAFNOSUPPORT"}
    assert {sock[f] for f in ("AF_CAN", "AF_UNIX", "AF_NETLINK")} == {"ok"}


def test_sandbox_file_system_is_read_only_but_private_tmp(guest):
    probe = step(guest, "hardening")["probe"]
    writes = probe["write"]
    assert writes.pop("/tmp/otsm-probe") == "ok"  # PrivateTmp=yes
    assert set(writes.values()) == {"EROFS"}, writes  # ProtectSystem=strict: /usr, /etc, venv
    assert probe["proc_sys_write"] == "EROFS"  # ProtectKernelTunables=yes
    assert probe["home_listdir"] != "ok"  # ProtectHome=yes
    assert "ubda" not in probe["dev"] and "tty1" not in probe["dev"]  # PrivateDevices=yes
    assert not probe["sees_pid1"]  # ProtectProc=invisible


def test_sandbox_refuses_privileged_calls(guest):
    probe = step(guest, "hardening")["probe"]
    assert probe["mount"] == "EPERM"
    assert probe["sethostname"] == "EPERM"
    assert probe["kill_pid1"] == "EPERM"


def test_systemd_analyze_security_rates_the_controller_ok(guest):
    sec = step(guest, "hardening")["security"]
    assert sec["exposure"] is not None, sec
    assert sec["rating"] in ("SAFE", "OK"), sec


# ----------------------------------------------------------------------------- instances


def test_two_template_instances_run_side_by_side(guest):
    two = step(guest, "two_instances")
    assert two["install"]["rc"] == 0 and two["start"]["rc"] == 0, two["start"]["err"]
    units = two["units"]
    for props in units.values():
        assert (props["ActiveState"], props["SubState"]) == ("active", "running"), props
    assert len({p["MainPID"] for p in units.values()}) == 2
    assert two["status_frames"]["0"] > 0 and two["status_frames"]["1"] > 0
    for unit, axis in ((systemd_checks.CONTROLLER, "axis0"), (systemd_checks.CONTROLLER1, "axis1")):
        assert f"config=/etc/otsm/{axis}.yaml" in two["bus_open"][unit][0]


# ----------------------------------------------------------------------------- RT_GROUP_SCHED


def test_rt_group_sched_trap_fails_loudly_with_the_documented_message(guest):
    rg = step(guest, "rt_group_sched")
    assert "cpu" not in rg["subtree_before"] and "cpu" in rg["subtree_after"]
    assert rg["start"]["rc"] != 0
    props = rg["props"]
    assert props["Result"] == "exit-code" and props["ExecMainStatus"] == "214", props
    journal = "\n".join(rg["journal"])
    documented = "status=214/SETSCHEDULER"
    assert documented in journal
    for doc in ("systemd/README.md", "systemd/otsm-controller@.service"):
        assert documented in (REPO / doc).read_text(), f"{doc} does not document {documented}"


def test_rt_group_sched_documented_fallback_runs_and_says_why(guest):
    rg = step(guest, "rt_group_sched")
    assert rg["fallback_start"]["rc"] == 0, rg["fallback_start"]["err"]
    assert rg["fallback_props"]["ActiveState"] == "active"
    evs = events(rg["fallback_journal"])
    failed = [e for e in evs if e.get("event") == "rt_step_failed"]
    assert failed and failed[0]["step"] == "sched" and failed[0]["error"] == "EPERM"
    realtime = next(e for e in evs if e.get("event") == "realtime")
    assert realtime["sched"] == "SCHED_OTHER"  # it runs anyway, and says so
    assert not [m for m in rg["fallback_journal"] if "Failed to parse" in m]  # a clean drop-in
    assert "rt_step_failed step=sched" in (REPO / "systemd/README.md").read_text()
