"""The paper's figures beyond Figs. 2-5: Fig. 1 (the time-optimal decelerating parabola and the
switching curve) and the zoomed steady-state x1(t) of Fig. 4, from ``otsm-sim --plot`` and
``otsm-trace plot``."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from support.sim_trace import write_sim_trace

from otsm_rt.config import load_scenario
from otsm_tools.sim import cli as sim_cli
from otsm_tools.sim.plots import time_optimal_arcs
from otsm_tools.trace import cli as trace_cli

PNG = b"\x89PNG\r\n\x1a\n"


def is_png(p: Path) -> bool:
    return p.is_file() and p.read_bytes()[:8] == PNG and p.stat().st_size > 10_000


@pytest.mark.parametrize("x1_0", [-1.0, 0.4])
def test_time_optimal_arcs_are_the_paper_s(x1_0):
    m, U = 0.1, 1.0
    x1a, x2a, x1d, x2d = time_optimal_arcs(m, U, x1_0)
    # from rest at x1_0, full force towards the origin, one switch on the curve at x1_0/2
    assert (x1a[0], x2a[0]) == (x1_0, 0.0)
    assert x1a[-1] == pytest.approx(x1_0 / 2) and x1d[0] == pytest.approx(x1_0 / 2)
    assert x2a[-1] == pytest.approx(x2d[0])
    # eq. (6): the decelerating trajectory is the parabola x1 = -m/(2U) x2|x2|, into the origin
    np.testing.assert_allclose(x1d, -m / (2 * U) * x2d * np.abs(x2d))
    assert (x1d[-1], x2d[-1]) == (0.0, 0.0)
    # each arc takes |x2_s| m/U: together the time-optimal 2 sqrt(m |x1_0| / U)
    assert 2 * abs(x2d[0]) * m / U == pytest.approx(2 * math.sqrt(m * abs(x1_0) / U))


def test_sim_plot_writes_fig_1_and_the_steady_state_zoom(tmp_path, capsys):
    out = tmp_path / "fig"
    assert sim_cli.main(["--scenario", "friction", "--plot", str(out)]) == 0
    printed = capsys.readouterr().out
    for name in ("time_optimal.png", "friction_steady.png"):
        assert is_png(out / name), name
        assert str(out / name) in printed


def test_trace_plot_writes_fig_1_and_the_steady_state_zoom(tmp_path, capsys):
    trace = tmp_path / "run.mcap"
    write_sim_trace(trace, load_scenario("harmonic"))
    out = tmp_path / "fig"
    assert trace_cli.main(["plot", str(trace), "--out", str(out)]) == 0
    printed = capsys.readouterr().out.split()
    for name in ("time_optimal.png", "steady_state.png", "phase_portrait.png"):
        assert is_png(out / name), name
        assert str(out / name) in printed
