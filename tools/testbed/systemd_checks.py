"""The shipped units under a real systemd: what a deployer wants seen before trusting them.

Runs inside the systemd guest (:mod:`otsm_tools.testbed.systemd_guest`) as root, with
``/opt/otsm/venv/bin/python``, once per boot; tests/test_systemd_guest.py asserts on what it
writes. It *observes* and never judges: every step stores what systemd, the journal, the bus and
the files showed in one JSON object (``--out``), so each property is one host-side test whose
failure names it. A step that raised stores ``{"error": traceback}`` and the later steps still
run. Timing in the guest is meaningless (one slow CPU, RT throttling): waits below are liveness
guards, never measurements.

Steps, in order (each needs the previous ones' units):
install -> vcan0 (networkd) -> start recorder, emulator, controller@axis0 -> frames -> watchdog
(SIGSTOP) -> stop (safe command) -> journal -> recorder's MCAP -> hardening probe -> axis0 +
axis1 side by side -> the RT_GROUP_SCHED trap (destructive: enables the cpu controller).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

CHANNEL = "vcan0"
CONTROLLER = "otsm-controller@axis0.service"
CONTROLLER1 = "otsm-controller@axis1.service"
EMULATOR = "otsm-plant-emulator.service"
RECORDER = "otsm-trace-record.service"
PROBE = "otsm-probe@axis0.service"
VENV = "/opt/otsm/venv"
PM_QOS = "otsm-cpu-latency.service"
UNIT_PROPS = ("ActiveState", "SubState", "Result", "StatusText", "MainPID", "NRestarts",
              "ExecMainCode", "ExecMainStatus", "Type", "NotifyAccess", "WatchdogUSec")
#: Liveness guard for anything that must happen (a unit reaching a state, frames arriving).
GUARD_S = 60.0
SO_RCVBUFFORCE = 33
#: The operator's edits of the installed bench configs for this guest. At the shipped 1 kHz the
#: two SCHED_FIFO loops cannot keep up on the guest's one ptrace-emulated CPU: they take the
#: whole RT budget (95 %), so systemd, journald, the recorder and these checks starve (the
#: recorder then drops most frames and overruns its stop timeout). At 100 Hz, with both
#: watchdogs at 200 ms (as the vcan integration tests widen them), the same units and the same
#: code paths run with CPU to spare. The plant's period is the scenario's (physics), so the
#: emulator gets a copy of its default scenario through /etc/otsm/plant.env, the knob its unit
#: documents. Every key must exist (a renamed key fails loudly here).
GUEST_PERIOD_US = 10000
GUEST_CONFIG = {
    "/etc/otsm/axis0.yaml": {"period_us": GUEST_PERIOD_US, "watchdog.feedback_timeout_periods": 20},
    "/etc/otsm/plant.yaml": {"command_timeout_periods": 20},
}
GUEST_SCENARIO = "/etc/otsm/guest-scenario.yaml"

_PROBE = r'''
"""Runs in the controller unit's own sandbox (a copy of the unit, ExecStart= replaced)."""
import ctypes, errno, json, os, socket

libc = ctypes.CDLL(None, use_errno=True)


def outcome(fn):
    try:
        fn()
        return "ok"
    except OSError as exc:
        return errno.errorcode.get(exc.errno, str(exc.errno))


def c_call(fn, *args):
    def call():
        if fn(*args) != 0:
            e = ctypes.get_errno()
            raise OSError(e, os.strerror(e))
    return call


def sock(fam, kind, proto=0):
    return lambda: socket.socket(fam, kind, proto).close()


def write(path):
    def w():
        with open(path, "w") as fh:
            fh.write("x")
        os.unlink(path)
    return w


status = {}
for line in open("/proc/self/status"):
    key, _, value = line.partition(":")
    status[key] = value.strip()
out = {
    "uid": os.getuid(),
    "euid": os.geteuid(),
    "CapEff": status.get("CapEff"), "CapPrm": status.get("CapPrm"),
    "CapBnd": status.get("CapBnd"), "CapAmb": status.get("CapAmb"),
    "NoNewPrivs": status.get("NoNewPrivs"), "Seccomp": status.get("Seccomp"),
    "sched_policy": os.sched_getscheduler(0),
    "socket": {
        "AF_INET": outcome(sock(socket.AF_INET, socket.SOCK_DGRAM)),
        "AF_INET6": outcome(sock(socket.AF_INET6, socket.SOCK_DGRAM)),
        "AF_PACKET": outcome(sock(socket.AF_PACKET, socket.SOCK_DGRAM)),
        "AF_CAN": outcome(sock(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)),
        "AF_UNIX": outcome(sock(socket.AF_UNIX, socket.SOCK_DGRAM)),
        "AF_NETLINK": outcome(sock(socket.AF_NETLINK, socket.SOCK_RAW, 0)),
    },
    "write": {p: outcome(write(p)) for p in (
        "/usr/otsm-probe", "/usr/local/otsm-probe", "/etc/otsm-probe", "/etc/otsm/otsm-probe",
        "/opt/otsm/venv/otsm-probe", "/var/otsm-probe", "/tmp/otsm-probe")},
    "proc_sys_write": outcome(write("/proc/sys/kernel/domainname")),
    "home_listdir": outcome(lambda: os.listdir("/root")),
    "mount": outcome(c_call(libc.mount, b"none", b"/tmp", b"tmpfs", 0, None)),
    "sethostname": outcome(c_call(libc.sethostname, b"probe", 5)),
    "kill_pid1": outcome(lambda: os.kill(1, 0)),
    "sees_pid1": os.path.exists("/proc/1/status"),
    "dev": sorted(os.listdir("/dev")),
    "sched_fifo": outcome(lambda: os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))),
    "mlockall": outcome(c_call(libc.mlockall, 3)),
}
print(json.dumps(out))
'''


# ----------------------------------------------------------------------------- helpers


def sh(*cmd: str, timeout: float = GUARD_S, check: bool = False) -> dict[str, Any]:
    """Run a command; its rc, stdout and stderr (never raises on a non-zero exit unless *check*)."""
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired as exc:
        raise RuntimeError(f"{' '.join(cmd)}: no answer within {timeout:g} s") from exc
    res = {"cmd": " ".join(cmd), "rc": p.returncode, "out": p.stdout, "err": p.stderr}
    if check and p.returncode != 0:
        raise RuntimeError(f"{res['cmd']} exited {p.returncode}: {p.stderr.strip()}")
    return res


def show(unit: str, props: Iterable[str] = UNIT_PROPS) -> dict[str, str]:
    """``systemctl show`` properties of *unit* as strings."""
    args = ["systemctl", "show", unit, "--no-pager"]
    for prop in props:
        args += ["-p", prop]
    out: dict[str, str] = {}
    for line in sh(*args, check=True)["out"].splitlines():
        key, _, value = line.partition("=")
        out[key] = value
    return out


def wait_for(pred: Callable[[], Any], guard: float = GUARD_S, step: float = 0.2) -> Any:
    """Poll *pred* until it returns something truthy (returned) or the guard passes (None)."""
    end = time.monotonic() + guard
    while True:
        got = pred()
        if got:
            return got
        if time.monotonic() > end:
            return None
        time.sleep(step)


def journal(unit: str, since_us: int = 0) -> list[dict[str, Any]]:
    """The unit's journal entries (its own lines and systemd's about it) since a realtime mark."""
    sh("journalctl", "--sync")
    res = sh("journalctl", "-u", unit, "-o", "json", "--no-pager", "--output-fields",
             "MESSAGE,PRIORITY,_PID,_COMM,SYSLOG_IDENTIFIER,__REALTIME_TIMESTAMP")
    out = []
    for line in res["out"].splitlines():
        try:
            e = json.loads(line)
        except ValueError:
            continue
        if int(e.get("__REALTIME_TIMESTAMP", 0)) < since_us:
            continue
        msg = e.get("MESSAGE")
        if isinstance(msg, list):  # journald's form for non-UTF-8 bytes
            msg = bytes(msg).decode("utf-8", "replace")
        out.append({"msg": msg or "", "prio": e.get("PRIORITY"), "pid": e.get("_PID"),
                    "comm": e.get("_COMM") or e.get("SYSLOG_IDENTIFIER"),
                    "t_us": int(e.get("__REALTIME_TIMESTAMP", 0))})
    return out


def set_keys(path: str, values: dict[str, Any]) -> dict[str, Any]:
    """Set dotted keys of a YAML config in place (as an operator edits it); old -> new values."""
    import yaml

    p = Path(path)
    data = yaml.safe_load(p.read_text())
    changed: dict[str, Any] = {}
    for dotted, value in values.items():
        *parents, leaf = dotted.split(".")
        node = data
        for key in parents:
            node = node[key]
        if leaf not in node:
            raise KeyError(f"{path}: no key {dotted}")
        changed[dotted] = [node[leaf], value]
        node[leaf] = value
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    p.chmod(0o644)
    return changed


def guest_scenario() -> dict[str, Any]:
    """The emulator unit's default scenario at the guest's period, selected in plant.env."""
    from otsm_rt import config

    env = show(EMULATOR, ["Environment"])["Environment"].split()
    name = dict(kv.split("=", 1) for kv in env)["OTSM_SCENARIO"]
    shutil.copy(config.scenario_path(name), GUEST_SCENARIO)
    changed = set_keys(GUEST_SCENARIO, {"controller.period_us": GUEST_PERIOD_US,
                                        "plant.period_us": GUEST_PERIOD_US})
    Path("/etc/otsm/plant.env").write_text(f"OTSM_SCENARIO={GUEST_SCENARIO}\nOTSM_CHANNEL={CHANNEL}\n")
    return {"from": name, **changed}


def now_us() -> int:
    return time.time_ns() // 1000


class Sniffer:
    """Every frame on the bus, with the kernel's receive time, decoded with the codec."""

    def __init__(self, channel: str = CHANNEL) -> None:
        import can

        self.bus = can.Bus(interface="socketcan", channel=channel)
        # A large receive queue: this thread may lag behind the RT loops, it must not lose the
        # frames that matter (the last command after a stop).
        self.bus.socket.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 16 << 20)
        self.frames: list[tuple[float, int, Any]] = []  # (time.time() stamp, arbitration id, frame)
        self.counters: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        from otsm_rt import codec

        while not self._stop.is_set():
            msg = self.bus.recv(0.1)
            if msg is None:
                continue
            try:
                frame = codec.decode(msg)
            except codec.DecodeError:
                frame = None
            self.frames.append((msg.timestamp, msg.arbitration_id, frame))

    def send(self, frame: Any, node: int) -> None:
        from otsm_rt import codec

        self.bus.send(codec.encode(frame, node))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()

    def of(self, node: int, type_name: str, since: float = 0.0,
           until: float = float("inf")) -> list[tuple[float, Any]]:
        from otsm_rt import codec

        want = codec.frame_id(node, codec.MsgType[type_name])
        return [(t, f) for t, aid, f in list(self.frames)
                if aid == want and f is not None and since <= t < until]

    def counts(self, since: float = 0.0) -> dict[str, int]:
        from otsm_rt import codec

        out: dict[str, int] = {}
        for t, aid, f in list(self.frames):
            if t < since:
                continue
            node, mtype = codec.split_id(aid)
            key = f"{node}:{mtype.name if mtype is not None else hex(aid)}"
            if f is None:
                key += ":undecodable"
            out[key] = out.get(key, 0) + 1
        return out


class Controller:
    """Sends lifecycle commands to one axis and watches its ControllerStatus frames."""

    def __init__(self, sniffer: Sniffer, node: int = 0) -> None:
        self.sn = sniffer
        self.node = node

    def command(self, name: str) -> None:
        from otsm_rt import codec

        # One alive counter per node for the whole run: the controller rejects a repeat.
        counter = self.sn.counters[self.node] = (self.sn.counters.get(self.node, 0) + 1) % 16
        self.sn.send(codec.Control(codec.ControlCmd[name], codec.Target.CONTROLLER,
                                   counter=counter), self.node)

    def state(self, since: float = 0.0) -> str | None:
        from otsm_rt import codec

        st = self.sn.of(self.node, "CONTROLLER_STATUS", since)
        return codec.State(st[-1][1].state).name if st else None

    def make_active(self, tries: int = 8) -> list[str]:
        """ENABLE (clearing a fault first) until a status frame says ACTIVE; the states seen."""
        seen: list[str] = []
        for _ in range(tries):
            mark = time.time()
            state = wait_for(lambda m=mark: self.state(m), 10.0)
            seen.append(str(state))
            if state == "ACTIVE":
                return seen
            if state == "FAULT":
                self.command("CLEAR_FAULT")
                time.sleep(0.3)
            self.command("ENABLE")
            time.sleep(0.5)
        return seen


# ----------------------------------------------------------------------------- the steps


class Checks:
    def __init__(self, out: Path) -> None:
        self.out = out
        self.results: dict[str, Any] = {"started": time.time()}
        self.sniffer: Sniffer | None = None

    def save(self) -> None:
        tmp = self.out.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.results, indent=1, default=str))
        os.replace(tmp, self.out)

    def step(self, name: str, fn: Callable[[], dict[str, Any]]) -> None:
        t0 = time.monotonic()
        print(f"systemd-checks: {name} ...", flush=True)
        try:
            res = fn()
        except Exception:
            res = {"error": traceback.format_exc()}
            print(f"systemd-checks: {name} raised:\n{res['error']}", file=sys.stderr, flush=True)
        res["step_s"] = round(time.monotonic() - t0, 2)
        self.results[name] = res
        self.save()

    # -- boot and install
    def boot(self) -> dict[str, Any]:
        return {
            "is_system_running": sh("systemctl", "is-system-running")["out"].strip(),
            "failed_units": sh("systemctl", "--failed", "--no-legend", "--plain")["out"].split(),
            "systemd_version": sh("systemctl", "--version")["out"].splitlines()[0],
            "pid1": Path("/proc/1/comm").read_text().strip(),
            "cgroup_controllers": Path("/sys/fs/cgroup/cgroup.controllers").read_text().split(),
            "pip_check": sh(f"{VENV}/bin/pip", "check")["rc"],
        }

    def install(self) -> dict[str, Any]:
        res: dict[str, Any] = {
            "install_units": sh(f"{VENV}/bin/otsm-install-units", "--bench")}
        res["guest_config"] = {path: set_keys(path, values)
                               for path, values in GUEST_CONFIG.items()}
        res["guest_config"][GUEST_SCENARIO] = guest_scenario()
        # The next steps otsm-install-units prints, as a deployer runs them.
        res["modules_load"] = sh("systemctl", "restart", "systemd-modules-load")
        res["daemon_reload"] = sh("systemctl", "daemon-reload")
        res["networkd"] = sh("systemctl", "restart", "systemd-networkd")
        res["files"] = {p: os.path.isfile(p) for p in (
            "/etc/systemd/system/otsm-controller@.service",
            "/etc/systemd/system/otsm-plant-emulator.service",
            "/etc/systemd/system/otsm-trace-record.service",
            "/etc/systemd/system/otsm-cpu-latency.service",
            "/etc/systemd/network/80-vcan0.netdev", "/etc/systemd/network/80-vcan0.network",
            "/etc/modules-load.d/otsm-vcan.conf", "/etc/otsm/axis0.yaml", "/etc/otsm/plant.yaml")}
        res["lsmod"] = sorted(line.split()[0] for line in
                              Path("/proc/modules").read_text().splitlines())
        return res

    def vcan(self) -> dict[str, Any]:
        def up() -> bool:
            try:
                flags = int(Path(f"/sys/class/net/{CHANNEL}/flags").read_text(), 16)
            except OSError:
                return False
            return bool(flags & 1)

        res: dict[str, Any] = {"up": bool(wait_for(up, 30.0))}
        res["type"] = Path(f"/sys/class/net/{CHANNEL}/type").read_text().strip() if \
            res["up"] else None
        res["ip_details"] = sh("ip", "-d", "link", "show", CHANNEL)["out"]
        idx = Path(f"/sys/class/net/{CHANNEL}/ifindex").read_text().strip() if res["up"] else ""
        state: dict[str, str] = {}
        with_state = wait_for(lambda: Path(f"/run/systemd/netif/links/{idx}").exists(), 10.0)
        if with_state:
            for line in Path(f"/run/systemd/netif/links/{idx}").read_text().splitlines():
                key, _, value = line.partition("=")
                state[key] = value
        res["networkd_link"] = state
        res["networkctl"] = sh("networkctl", "status", CHANNEL, "--no-pager")["out"]
        return res

    # -- the three units
    def start(self) -> dict[str, Any]:
        self.sniffer = Sniffer()
        self.results["_marks"] = {"start_us": now_us()}
        res: dict[str, Any] = {}
        for unit in (RECORDER, EMULATOR, CONTROLLER):
            started = sh("systemctl", "start", unit)
            # Type=notify: `systemctl start` returns once READY=1 arrived (or the start failed).
            props = show(unit)
            if props.get("Type") == "simple":
                # READY=1 and STATUS= come in one datagram (Notifier.ready): wait for the text.
                wait_for(lambda u=unit: show(u, ["StatusText"])["StatusText"], 30.0)
                props = show(unit)
            res[unit] = {"start": started, "props": props,
                         "sched": self._sched(int(props.get("MainPID") or 0))}
        # Pulled in by both RT units (Wants=); skipped by its condition where the kernel has
        # no PM QoS device (this guest), never failed.
        res[PM_QOS] = {"props": show(PM_QOS, ["LoadState", "ActiveState", "Result",
                                              "ConditionResult"]),
                       "device": os.path.exists("/dev/cpu_dma_latency")}
        return res

    @staticmethod
    def _sched(pid: int) -> dict[str, Any] | None:
        if pid <= 0:
            return None
        try:
            return {"policy": os.sched_getscheduler(pid),
                    "priority": os.sched_getparam(pid).sched_priority}
        except OSError as exc:
            return {"error": str(exc)}

    def frames(self) -> dict[str, Any]:
        sn = self.sniffer
        assert sn is not None
        mark = time.time()
        time.sleep(2.0)
        before = sn.counts(mark)
        ctl = Controller(sn)
        states = ctl.make_active()
        mark2 = time.time()
        time.sleep(1.5)
        forces = [f.applied_force for _, f in sn.of(0, "EMULATOR_DEBUG", mark2)]
        commands = [f.force for _, f in sn.of(0, "FORCE_COMMAND", mark2)]
        return {"counts": before, "enable_states": states, "state_after": ctl.state(mark2),
                "applied_nonzero": sum(1 for x in forces if x != 0.0),
                "applied_total": len(forces),
                "commands_nonzero": sum(1 for x in commands if x != 0.0)}

    def watchdog(self) -> dict[str, Any]:
        from otsm_rt import codec

        sn = self.sniffer
        assert sn is not None
        ctl = Controller(sn)
        res: dict[str, Any] = {"enable_states": ctl.make_active()}
        before = show(CONTROLLER)
        res["before"] = before
        pid = int(before["MainPID"])
        since_us = now_us()
        pre = time.time()
        time.sleep(0.5)
        res["applied_nonzero_before"] = sum(
            1 for _, f in sn.of(0, "EMULATOR_DEBUG", pre) if f.applied_force != 0.0)
        t_stop = time.time()
        os.kill(pid, signal.SIGSTOP)

        def restarted() -> dict[str, str] | None:
            p = show(CONTROLLER)
            ok = (int(p["NRestarts"]) > int(before["NRestarts"]) and p["ActiveState"] == "active"
                  and p["SubState"] == "running" and p["MainPID"] not in ("0", str(pid)))
            return p if ok else None

        after = wait_for(restarted, GUARD_S)
        res["after"] = after or show(CONTROLLER)
        res["restarted"] = after is not None
        # The stall: from SIGSTOP to the first frame of the new controller process.
        wait_for(lambda: sn.of(0, "CONTROLLER_STATUS", t_stop), 20.0)
        new_frames = sn.of(0, "CONTROLLER_STATUS", t_stop) + sn.of(0, "FORCE_COMMAND", t_stop)
        t_back = min((t for t, _ in new_frames), default=time.time())
        debug = sn.of(0, "EMULATOR_DEBUG", t_stop, t_back)
        status = sn.of(0, "EMULATOR_STATUS", t_stop, t_back)
        timeout_bit = int(codec.EmuFlag.COMMAND_TIMEOUT)
        t_flag = min((t for t, f in status if f.flags & timeout_bit), default=None)
        res["stall"] = {
            "emulator_debug_frames": len(debug),
            "emulator_status_frames": len(status),
            "command_timeout_flagged": t_flag is not None,
            "states": sorted({codec.EmuState(f.state).name for _, f in status}),
            "applied_after_flag": sorted({f.applied_force for t, f in debug
                                          if t_flag is not None and t >= t_flag}),
            "applied_after_flag_frames": sum(1 for t, _ in debug
                                             if t_flag is not None and t >= t_flag),
            "controller_frames_in_stall": len(sn.of(0, "FORCE_COMMAND", t_stop + 0.05, t_back)),
        }
        res["journal"] = [e["msg"] for e in journal(CONTROLLER, since_us)
                          if e["comm"] in ("systemd", "init")]
        return res

    def stop(self) -> dict[str, Any]:
        from otsm_rt import codec

        sn = self.sniffer
        assert sn is not None
        ctl = Controller(sn)
        res: dict[str, Any] = {"enable_states": ctl.make_active()}
        pre = time.time()
        time.sleep(0.5)
        res["state_before_stop"] = ctl.state(pre)
        res["commands_nonzero_before"] = sum(
            1 for _, f in sn.of(0, "FORCE_COMMAND", pre) if f.force != 0.0)
        pid = show(CONTROLLER)["MainPID"]
        since_us = now_us()
        t_stop = time.time()
        res["systemctl_stop"] = sh("systemctl", "stop", CONTROLLER)
        time.sleep(1.0)
        cmds = sn.of(0, "FORCE_COMMAND", t_stop)
        last = cmds[-1][1] if cmds else None
        res["last_command"] = None if last is None else {
            "force": last.force, "safe": bool(last.safe), "fault": bool(last.fault)}
        res["commands_after_stop"] = len(cmds)
        statuses = sn.of(0, "CONTROLLER_STATUS", t_stop)
        res["last_status_state"] = codec.State(statuses[-1][1].state).name if statuses else None
        res["after"] = show(CONTROLLER)
        res["daemon_journal"] = [e["msg"] for e in journal(CONTROLLER, since_us)
                                 if str(e["pid"]) == pid]
        return res

    def journal_lines(self) -> dict[str, Any]:
        entries = journal(CONTROLLER)
        daemon = [e for e in entries if e["comm"] not in ("systemd", "init")]
        return {"daemon": [{"msg": e["msg"], "prio": e["prio"]} for e in daemon],
                "systemd": [e["msg"] for e in entries if e["comm"] in ("systemd", "init")]}

    def recorder(self) -> dict[str, Any]:
        from mcap.reader import make_reader

        from otsm_rt import codec
        from otsm_tools.trace.frames import iter_raw
        from otsm_tools.trace.mcap_io import TraceReader

        res: dict[str, Any] = {"stop": sh("systemctl", "stop", RECORDER), "after": show(RECORDER)}
        files = sorted(glob.glob("/var/lib/private/otsm-trace/trace-*.mcap"))
        res["files"] = files
        res["journal"] = [e["msg"] for e in journal(RECORDER)]
        if not files:
            return res
        path = files[-1]
        reader = TraceReader(path, progress=False, warn=lambda _t: None)
        counts: dict[str, int] = {}
        last_cmd = None
        for _t, msg in iter_raw(reader):
            node, mtype = codec.split_id(msg.arbitration_id)
            key = f"{node}:{mtype.name if mtype is not None else hex(msg.arbitration_id)}"
            counts[key] = counts.get(key, 0) + 1
            if mtype == codec.MsgType.FORCE_COMMAND and node == 0:
                last_cmd = codec.decode(msg)
        st = reader.status
        res["status"] = {"complete": st.complete, "footer": st.footer,
                         "truncated": st.truncated, "detail": st.detail, "chunks": st.chunks}
        res["counts"] = counts
        res["last_command"] = None if last_cmd is None else {
            "force": last_cmd.force, "safe": bool(last_cmd.safe)}
        res["metadata"] = sorted(reader.metadata)
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
        res["summary"] = None if summary is None else {
            "chunk_indexes": len(summary.chunk_indexes),
            "messages": summary.statistics.message_count if summary.statistics else None}
        res["mode"] = oct(os.stat(path).st_mode & 0o777)
        return res

    def hardening(self) -> dict[str, Any]:
        # The probe runs in a copy of the installed controller unit: the same sandbox lines,
        # only ExecStart= (and the notify/watchdog protocol a probe does not speak) replaced.
        unit = Path("/etc/systemd/system/otsm-controller@.service").read_text()
        Path("/etc/systemd/system/otsm-probe@.service").write_text(unit)
        dropin = Path("/run/systemd/system/otsm-probe@.service.d")
        dropin.mkdir(parents=True, exist_ok=True)
        (dropin / "probe.conf").write_text(
            "[Service]\nType=oneshot\nWatchdogSec=0\nRestart=no\nExecStart=\n"
            f"ExecStart={VENV}/bin/python /usr/local/lib/otsm-probe.py\n"
            "StandardOutput=truncate:/run/otsm-probe.json\n")
        probe = Path("/usr/local/lib/otsm-probe.py")
        probe.write_text(_PROBE)
        probe.chmod(0o644)
        sh("systemctl", "daemon-reload", check=True)
        res: dict[str, Any] = {"start": sh("systemctl", "start", PROBE)}
        try:
            res["probe"] = json.loads(Path("/run/otsm-probe.json").read_text())
        except (OSError, ValueError) as exc:
            res["probe_error"] = str(exc)
            res["probe_journal"] = [e["msg"] for e in journal(PROBE)]
        sec = sh("systemd-analyze", "security", CONTROLLER, "--no-pager")
        m = re.search(r"Overall exposure level for \S+: ([0-9.]+) (\w+)", sec["out"])
        res["security"] = {"rc": sec["rc"], "exposure": float(m.group(1)) if m else None,
                           "rating": m.group(2) if m else None}
        return res

    def two_instances(self) -> dict[str, Any]:
        res: dict[str, Any] = {
            "install": sh(f"{VENV}/bin/otsm-install-units", "--axis", "axis1")}
        # A second axis is a second node id (and the guest's rate, as for axis0).
        res["config"] = set_keys("/etc/otsm/axis1.yaml", {
            **GUEST_CONFIG["/etc/otsm/axis0.yaml"], "axis.node_id": 1})
        sn = self.sniffer
        assert sn is not None
        res["start"] = sh("systemctl", "start", CONTROLLER, CONTROLLER1)
        mark = time.time()
        wait_for(lambda: sn.of(0, "CONTROLLER_STATUS", mark) and
                 sn.of(1, "CONTROLLER_STATUS", mark), 20.0)
        time.sleep(1.0)
        res["units"] = {u: show(u) for u in (CONTROLLER, CONTROLLER1)}
        res["status_frames"] = {str(n): len(sn.of(n, "CONTROLLER_STATUS", mark)) for n in (0, 1)}
        res["bus_open"] = {u: [e["msg"] for e in journal(u) if "event=bus_open" in e["msg"]][-1:]
                           for u in (CONTROLLER, CONTROLLER1)}
        res["stop"] = sh("systemctl", "stop", CONTROLLER, CONTROLLER1)
        return res

    def rt_group_sched(self) -> dict[str, Any]:
        # Every SCHED_FIFO task out of the child cgroups first: with one there the kernel would
        # refuse to enable the cpu controller at all.
        sh("systemctl", "stop", CONTROLLER, CONTROLLER1, EMULATOR)
        res: dict[str, Any] = {
            "subtree_before": Path("/sys/fs/cgroup/cgroup.subtree_control").read_text().split()}
        # Any unit with a CPU weight makes systemd enable the cpu controller.
        res["weight_unit"] = sh("systemd-run", "--unit=otsm-cpu-weight", "-p", "CPUWeight=50",
                                "/bin/sleep", "600")
        wait_for(lambda: "cpu" in Path("/sys/fs/cgroup/cgroup.subtree_control").read_text(), 10)
        res["subtree_after"] = Path("/sys/fs/cgroup/cgroup.subtree_control").read_text().split()
        since_us = now_us()
        res["start"] = sh("systemctl", "start", CONTROLLER)
        res["props"] = show(CONTROLLER)
        res["journal"] = [e["msg"] for e in journal(CONTROLLER, since_us)]
        sh("systemctl", "stop", CONTROLLER)
        sh("systemctl", "reset-failed", CONTROLLER)
        # The documented way out on such a kernel: drop the policy, the daemon says why.
        dropin = Path(f"/run/systemd/system/{CONTROLLER}.d")
        dropin.mkdir(parents=True, exist_ok=True)
        (dropin / "50-no-fifo.conf").write_text(
            "[Service]\nCPUSchedulingPolicy=\n")
        sh("systemctl", "daemon-reload", check=True)
        since_us = now_us()
        res["fallback_start"] = sh("systemctl", "start", CONTROLLER)
        res["fallback_props"] = show(CONTROLLER)
        res["fallback_journal"] = [e["msg"] for e in journal(CONTROLLER, since_us)]
        sh("systemctl", "stop", CONTROLLER, "otsm-cpu-weight")
        shutil.rmtree(dropin)
        sh("systemctl", "daemon-reload")
        return res

    def run(self) -> None:
        for name, fn in (
            ("boot", self.boot), ("install", self.install), ("vcan0", self.vcan),
            ("start", self.start), ("frames", self.frames), ("watchdog", self.watchdog),
            ("stop", self.stop), ("journal", self.journal_lines), ("recorder", self.recorder),
            ("hardening", self.hardening), ("two_instances", self.two_instances),
            ("rt_group_sched", self.rt_group_sched),
        ):
            self.step(name, fn)
        if self.sniffer is not None:
            self.sniffer.close()
        self.results["finished"] = time.time()
        self.save()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="systemd-checks.json", help="where the results go")
    args = p.parse_args(argv)
    if os.getpid() == 1 or Path("/proc/1/comm").read_text().strip() != "systemd":
        print("systemd-checks: run this inside the systemd guest (PID 1 is not systemd)",
              file=sys.stderr)
        return 2
    Checks(Path(args.out)).run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
