"""benchmarks/bench_hotpath.py runs end to end on the host: the real daemon on the lean path
(and on the generic one) and the C echo over a socketpair. Nothing here is timed: the test
checks that every responder answered, on the path it claims, and that figures came out."""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
import bench_hotpath as hot  # noqa: E402  (a script, not a package)


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_every_responder_answers_and_the_daemon_says_which_path_it_ran():
    # A child process: the bench turns its own process SCHED_FIFO (it is the plant).
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_hotpath.py"),
                           "--rounds", "1", "--seconds", "0.3", "--warmup", "0.1", "--json"],
                          capture_output=True, text=True, timeout=300, check=False)
    r = json.loads(proc.stdout)
    assert proc.returncode == 0, ([t.get("error") for t in r["turns"]], proc.stderr[-2000:])
    by = {t["responder"]: t for t in r["turns"]}
    assert set(by) == {"controller", "generic", "c", "cshaped"}
    for name, t in by.items():
        assert t["latency_us"]["n"] > 0.5 * t["ticks"], (name, t)
        assert t["latency_us"]["p50"] > 0
        assert t["rc"] == 0, (name, t)
    assert by["controller"]["daemon"]["path"] == "lean"
    assert by["generic"]["daemon"]["path"] == "generic"
    assert by["controller"]["daemon"]["faults"] == "none"
    assert {"controller/c", "generic/c", "controller/cshaped", "cshaped/c"} <= set(r["ratios"])
    assert "socketpair" in r["machine"]["machine"]


def test_unknown_responder_is_refused():
    with pytest.raises(SystemExit, match="unknown responder 'rust'"):
        hot.main(["--responders", "controller,rust"])


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_the_bench_gives_its_process_its_scheduling_back():
    """It makes itself the FIFO plant for the run; whoever called it must not stay RT."""
    before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        rc = hot.main(["--responders", "c", "--rounds", "1", "--seconds", "0.1",
                       "--warmup", "0.05", "--json"])
    assert rc == 0
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before
