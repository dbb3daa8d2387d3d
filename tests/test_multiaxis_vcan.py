"""Several axes on one SocketCAN bus (in the UML guest in CI): ``otsm-bench --axes 3``.

The guest has one CPU; seven loops at 1 kHz (three plants, three controllers, the recorder)
overrun it, so these runs use 100 Hz on every axis (``--set`` with no axis prefix applies to
all) and watchdogs of 100 periods. They judge settling with the guest's band (GUEST_TOL) and
assert no timing.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from support.guest import GUEST_TOL

from otsm_tools.bench.cli import format_axes_report

pytestmark = pytest.mark.vcan

REPO = Path(__file__).resolve().parents[1]
RUN_TIMEOUT_S = 300  # a hung bench fails the test instead of hanging CI (not a timing check)
RATE = ("--set", "controller.period_us=10000", "--set", "plant.period_us=10000")
# Watchdogs of 100 periods (1 s): a guest stall under host load must not trip them (as the
# other bench vcan tests); killing an emulator still trips its controller's.
CALM = ("--set", "controller.watchdog.feedback_timeout_periods=100",
        "--set", "controller.watchdog.max_feedback_age_periods=100",
        "--set", "plant.command_timeout_periods=100",
        "--set", "plant.stale_command_periods=16")
AXES = ("--bus", "socketcan", "--scenario", "none", "--axes", "3", "--json", "--no-plot",
        *RATE, *CALM, *GUEST_TOL)


def bench(*argv: str, **kw) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "otsm_tools.bench", *argv], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def report_of(out: str) -> dict:
    (line,) = [ln for ln in out.splitlines() if ln.strip()]
    return json.loads(line)


def test_three_axes_all_settle_each_on_its_own_frames(tmp_path: Path) -> None:
    proc = bench(*AXES, "--duration", "3", "--out", str(tmp_path))
    out, err = proc.communicate(timeout=RUN_TIMEOUT_S)
    r = report_of(out)
    assert proc.returncode == 0, format_axes_report(r) + err[-3000:]
    assert r["ok"] and r["settled"] and r["errors"] == []
    assert [a["node_id"] for a in r["axes"]] == [0, 1, 2]
    for a in r["axes"]:
        assert a["ok"] and a["settled"] and isinstance(a["settling_time_s"], float), a["errors"]
        assert a["controller_faults"] == "none" and a["trace_complete"]
        assert a["reaction_latency_us"]["count"] > 0
        # kernel filters: not one of the other two axes' frames reached this controller
        assert a["foreign_frames"] == 0, a
    load = r["bus_load"]
    assert load["bitrate"] == 1e6 and load["frames_per_s"] > 0
    assert 0 < load["per_axis_percent"] < load["percent"]
    assert load["max_axes"] >= 3  # the wire carried these three
    assert r["bench_load"]["processes"] == 7


def test_killing_one_axis_emulator_faults_that_axis_only(tmp_path: Path) -> None:
    proc = bench(*AXES, "--duration", "6", "--out", str(tmp_path))
    try:
        pids = tmp_path / "pids.json"
        while not pids.exists():  # written once every loop runs
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.05)
        time.sleep(1.5)  # let the axes settle first (not a threshold: any moment would do)
        plant1 = json.loads(pids.read_text())["plant1"]
        import os

        os.kill(plant1, signal.SIGKILL)
        out, err = proc.communicate(timeout=RUN_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    r = report_of(out)
    table = format_axes_report(r)
    assert proc.returncode == 1, table
    assert not r["ok"] and r["errors"] == [], table  # the run went on: no run-wide error
    a0, a1, a2 = r["axes"]
    assert not a1["ok"] and "FEEDBACK_TIMEOUT" in a1["controller_faults"], table
    assert any("plant1 died during the run" in e for e in a1["errors"]), table
    for a in (a0, a2):
        assert a["ok"] and a["settled"] and a["controller_faults"] == "none", table
        assert a["errors"] == [], table
