"""The velocity set point on SocketCAN (issue 11's acceptance): the HIL bench follows the ramp
and reports the settling time the offline simulator gives for the same scenario.

Runs natively with vcan0, else in the guest (``tools/uml_run.py -- .venv/bin/python -m pytest
-m vcan tests/test_reference_vcan.py``). The bench's orchestration and report are the shipped
ones (:func:`otsm_tools.bench.cli.run_processes`, :func:`~otsm_tools.bench.cli.build_report`),
with the guest watchdog widths of tests/integration_helpers.py.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from integration_helpers import CHANNEL, READY_TIMEOUT_S, RT_FLAGS, scenario
from support.guest import GUEST_TOL

from otsm_rt.config import load_scenario
from otsm_tools.bench.cli import build_parser as bench_parser
from otsm_tools.bench.cli import build_report, run_processes
from otsm_tools.sim.engine import metrics, simulate

pytestmark = pytest.mark.vcan

WHERE = "UML guest" if os.environ.get("OTSM_UML_GUEST") == "1" else "native vcan"
RAMP = "controller.setpoint.velocity=0.1"
DURATION_S = 3.0


def test_bench_velocity_setpoint_settles_like_the_simulator(tmp_path: Path, capsys) -> None:
    args = bench_parser().parse_args([
        "--scenario", "none", "--set", RAMP, "--channel", CHANNEL, "--duration", str(DURATION_S),
        "--json", "--no-plot", *RT_FLAGS, "--ready-timeout", str(READY_TIMEOUT_S), *GUEST_TOL])
    scn = scenario("none", RAMP)
    run = run_processes(args, scn, tmp_path)
    report = build_report(args, scn, tmp_path, run, "socketcan", WHERE)
    sim = metrics(simulate(load_scenario("none", [RAMP])), tol=args.tol)
    with capsys.disabled():
        print(f"\n[{WHERE}] settling time: bench {report.get('settling_time_s')} s, otsm-sim "
              f"{sim['settling_time_s']} s; bench final |x1| {report.get('final_abs_x1')}")
    assert report["errors"] == [], report["errors"]
    assert report["settled"], report
    assert report["final_abs_x1"] < args.tol
    assert report["settling_time_s"] == pytest.approx(sim["settling_time_s"], rel=0.05)
