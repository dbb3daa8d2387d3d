"""otsm-ctl on vcan0 against the shipped processes: commissioning an axis from the shell.

``otsm-controller`` (without ``--auto-enable``) and ``otsm-plant`` run as processes, started as
tests/integration_helpers.py starts them (guest watchdog widths included); ``otsm-ctl`` runs as
the installed command, one process per step, as an operator would type it. Its own waits are
the assertions (the state change on ControllerStatus, the position held within the tolerance);
``--timeout`` is a liveness guard. What must be on the wire is checked from a second reader.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from integration_helpers import CHANNEL, NODE, READY_TIMEOUT_S, Bench, Probe, scenario

from otsm_rt.codec import ControllerStatus, Encoder, Fault, ForceCommand, MsgType, State
from otsm_tools.bench.procs import Child, wait_ready

pytestmark = pytest.mark.vcan

#: Liveness guard for each otsm-ctl wait (the guest stalls for tens of ms; never a limit).
GUARD_S = "20"
TOLERANCE = 1e-3
#: ForceCommand frames read after a disable (100 ms of the 1 kHz loop).
SAFE_FRAMES = 100


def otsm_ctl(state_dir: Path, *argv: str) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("otsm-ctl")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "otsm_tools.ctl"]
    return subprocess.run(
        [*cmd, *argv, "--interface", "socketcan", "--channel", CHANNEL, "--node", str(NODE)],
        capture_output=True, text=True, timeout=120,
        env=dict(os.environ, OTSM_CTL_STATE_DIR=str(state_dir)))


def _start(children: list[Child]) -> None:
    for c in children:
        c.ready = False
        c.start()
    bad = wait_ready(children, READY_TIMEOUT_S)
    assert bad is None, f"{bad.name} did not send READY=1:\n{bad.log_tail(30)}"


def test_commission_an_axis_with_otsm_ctl(tmp_path):
    state = tmp_path / "ctl-state"

    def ctl(*argv: str, ok: bool = True) -> subprocess.CompletedProcess:
        r = otsm_ctl(state, *argv)
        if ok:
            assert r.returncode == 0, f"otsm-ctl {' '.join(argv)}: {r.stderr}{r.stdout}"
        return r

    def status() -> dict:
        return json.loads(ctl("status", "--json", "--timeout", GUARD_S).stdout)

    with Bench(tmp_path / "run", scenario("friction")) as b:
        b.controller.argv.remove("--auto-enable")  # the operator enables the axis
        # The plant is started after the probe: the controller's first valid feedback makes it
        # READY, which is what `status` must find (no trace recorder needed here).
        with Probe([MsgType.CONTROLLER_STATUS]) as probe:
            _start([b.controller])
            _start([b.plant])
            probe.wait_for(lambda f: isinstance(f, ControllerStatus) and f.state != State.INIT,
                           "ControllerStatus after the first feedback")
        d = status()
        assert (d["state"], d["faults"]) == ("READY", [])
        assert d["position"] == pytest.approx(-1.0, abs=1e-3)  # at rest where the plant started

        r = ctl("enable", "--timeout", GUARD_S)
        assert "READY -> ACTIVE" in r.stdout
        assert status()["state"] == "ACTIVE"

        r = ctl("move", "0.5", "--wait", "--tolerance", str(TOLERANCE), "--timeout", GUARD_S)
        final = float(r.stdout.rsplit("position ", 1)[1].rstrip(")\n"))
        assert abs(final - 0.5) < TOLERANCE, r.stdout

        r = ctl("disable", "--timeout", GUARD_S)
        assert "ACTIVE -> READY" in r.stdout
        with Probe([MsgType.FORCE_COMMAND]) as wire:  # opened after READY was confirmed
            cmds = [wire.wait_for(lambda f: isinstance(f, ForceCommand), "a ForceCommand")
                    for _ in range(SAFE_FRAMES)]
        assert all(c.safe and c.force == 0.0 for c in cmds)

        # A latched fault whose cause goes away: the plant dies, comes back, CLEAR_FAULT.
        with Probe([MsgType.CONTROLLER_STATUS, MsgType.ENCODER]) as probe:
            b.kill(b.plant)
            probe.wait_for(lambda f: isinstance(f, ControllerStatus) and f.state == State.FAULT,
                           "FAULT after the plant died")
            r = ctl("enable", "--timeout", "1", ok=False)
            assert r.returncode == 1
            assert "ENABLE refused: still FAULT (FEEDBACK_TIMEOUT)" in r.stderr
            _start([b.plant])
            probe.wait_for(lambda f: isinstance(f, Encoder), "Encoder frames again")
        d = status()
        assert d["state"] == "FAULT" and d["faults"] == [Fault.FEEDBACK_TIMEOUT.name]
        r = ctl("clear", "--timeout", GUARD_S)
        assert "FAULT (FEEDBACK_TIMEOUT) -> READY" in r.stdout
        d = status()
        assert (d["state"], d["faults"]) == ("READY", [])
        assert d["rejected_total"] == 0  # no command of the session cost a rejected frame

        r = ctl("stop", "--timeout", GUARD_S)
        assert r.stdout.startswith("STOP:")
        assert b.controller.proc.wait(timeout=30) == 0
