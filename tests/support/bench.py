"""``otsm-bench`` as a user runs it, for the bench's tests, and the guest's calm settings."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from support.guest import GUEST_TOL

REPO = Path(__file__).resolve().parents[2]
RUN_TIMEOUT_S = 300  # a hung bench fails the test instead of hanging CI (not a timing check)


def run_bench(*argv: str, cwd: Path = REPO) -> subprocess.CompletedProcess[str]:
    """``otsm-bench ARGV`` as a process (as a user runs it); stdout/stderr captured."""
    env = dict(os.environ)
    env.pop("OTSM_BENCH_PROGRESS", None)
    return subprocess.run([sys.executable, "-m", "otsm_tools.bench", *argv], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=RUN_TIMEOUT_S)


def report_of(proc: subprocess.CompletedProcess[str]) -> dict:
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, f"--json must print exactly one line:\n{proc.stdout}\n{proc.stderr}"
    return json.loads(lines[0])


# The guest has one CPU and is itself a process on a busy host: it sometimes stalls for tens of
# milliseconds, and now and then (measured: ~1 in 10 two-second runs) the stall hits the plant
# and not the controller, so the strict 3-period feedback timeout latches FEEDBACK_TIMEOUT. Here
# the point is the bench and its report, not the watchdog (tests/test_integration_vcan.py
# tests that), so both timeouts are raised explicitly -- the bench's own --set path.
# The same stalls push the axis out of the default band (support/guest.py).
CALM = ("--set", "controller.watchdog.feedback_timeout_periods=100",
        "--set", "controller.watchdog.max_feedback_age_periods=100",
        "--set", "plant.command_timeout_periods=100",
        "--set", "plant.stale_command_periods=16", *GUEST_TOL)
