"""Several axes on one bus, host side: the ``--set axisK.`` syntax, the per-axis scenarios and
report table, the bus-load arithmetic against a hand-computed stuffed frame.

The runs on SocketCAN (three axes settle; one axis' emulator killed faults that axis only) are
in test_multiaxis_vcan.py.
"""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from otsm_tools.bench import cli as bench
from otsm_tools.bench.report import wire_load
from otsm_tools.trace.busload import frame_bits


def args_of(*argv: str) -> argparse.Namespace:
    return bench.build_parser().parse_args(list(argv))


def test_plain_set_applies_to_every_axis_axis_set_to_its_own_only() -> None:
    sets = ["plant.mass=0.3", "axis2.plant.mass=0.2", "axis0.controller.law.alpha=0.5",
            "duration_s=1"]
    assert bench.axis_sets(sets, 3) == [
        ["plant.mass=0.3", "duration_s=1", "controller.law.alpha=0.5"],
        ["plant.mass=0.3", "duration_s=1"],
        ["plant.mass=0.3", "duration_s=1", "plant.mass=0.2"]]
    scns = bench.axis_scenarios(args_of("--scenario", "none", "--axes", "3", *(
        f"--set={s}" for s in sets)))
    assert [s.controller.node_id for s in scns] == [0, 1, 2]
    assert [s.plant.node_id for s in scns] == [0, 1, 2]
    assert [s.plant.mass for s in scns] == [0.3, 0.3, 0.2]  # the axis' own set comes last
    assert [s.controller.law.alpha for s in scns] == [0.5, 0.6, 0.6]


def test_one_axis_keeps_the_scenario_node_id() -> None:
    (scn,) = bench.axis_scenarios(args_of("--scenario", "none",
                                          "--set", "controller.axis.node_id=5",
                                          "--set", "plant.axis.node_id=5"))
    assert scn.controller.node_id == 5


@pytest.mark.parametrize(("argv", "msg"), [
    (["--axes", "3", "--set", "axis3.plant.mass=0.2"], "axis3 does not exist"),
    (["--axes", "2", "--set", "axis1.controller.axis.node_id=0",
      "--set", "axis1.plant.axis.node_id=0"], "both use node id 0"),
    (["--axes", "0"], "--axes: must be at least 1"),
    (["--axes", "2", "--bus", "virtual"], "--bus virtual runs one axis only"),
    (["--bitrate", "0"], "--bitrate"),
    (["--axes", "2", "--set", "axis1.plant.nonsense=1"], "nonsense"),
])
def test_bad_axis_arguments_exit_2_before_anything_starts(tmp_path, capsys, argv, msg) -> None:
    out = tmp_path / "run"
    assert bench.main(["--scenario", "none", "--bus", "socketcan", "--out", str(out),
                       *argv]) == bench.EXIT_USAGE
    assert msg in capsys.readouterr().err
    assert not out.exists()


def test_stuffed_length_of_a_hand_computed_frame() -> None:
    # Standard id 0, DLC 0: SOF, 11 id bits, RTR, IDE, r0, 4 DLC bits = 19 dominant bits; the
    # CRC-15 of all zeros is 0, so SOF..CRC is 34 zeros: a stuff bit after every 5 of them
    # (the recessive stuff bit starts a new run) = 6; then 13 bits of delimiters, ACK, EOF and
    # intermission. 34 + 6 + 13 = 53 bits.
    bits = frame_bits(np.array([0]), np.array([False]), np.array([False]), np.array([0]),
                      np.zeros((1, 8), dtype=np.uint8))
    assert bits.tolist() == [53]


def test_wire_load_arithmetic() -> None:
    # 1000 such frames in one second from two axes, on a 1 Mbit/s wire
    raw = {"duration_s": 1.0, "frames": 1000, "bits_per_s": 53_000.0,
           "mean_bits_per_frame": 53.0, "peak_percent": 5.3}
    w = wire_load(raw, 2, 1e6, 70.0)
    # a busier 100 ms window sets the per-axis share (the mean includes start and stop)
    assert wire_load({**raw, "peak_percent": 8.0}, 2, 1e6, 70.0)["max_axes"] == 25
    assert w["frames_per_s"] == 1000.0
    assert w["percent"] == pytest.approx(5.3)
    assert w["per_axis_percent"] == pytest.approx(2.65)
    assert w["max_axes"] == 37  # floor(100 / 2.65)
    assert w["max_axes_below_warning"] == 26  # floor(70 / 2.65)
    assert w["warning"] is None
    # the same frames on a 62.5 kbit/s wire: 84.8 % -> warned, and one axis more would not fit
    # (the per-axis share comes from the busier of the mean and the 100 ms peak: the mean here)
    slow = wire_load(raw, 2, 62_500.0, 70.0)
    assert slow["percent"] == pytest.approx(84.8)
    assert slow["max_axes"] == 2 and slow["max_axes_below_warning"] == 1
    assert "84.8 %" in slow["warning"] and "70 %" in slow["warning"]


def _axis(node: int, ok: bool, faults: str = "none") -> dict:
    return {"node_id": node, "ok": ok, "settled": ok, "settling_time_s": 0.7 if ok else None,
            "left_band_at": None, "residual_band": 0.01, "regime": "sliding",
            "reaction_latency_us": {"p50": 90.0, "p99": 400.0}, "missed_periods": 0,
            "controller_faults": faults, "errors": [] if ok else ["plant1 died during the run"]}


def test_axes_table_has_a_row_per_axis_and_names_the_failed_one() -> None:
    raw = {"duration_s": 2.0, "frames": 12_000, "bits_per_s": 700_000.0,
           "mean_bits_per_frame": 116.7, "peak_percent": 72.0}
    r = {"scenario": "none", "bus": "socketcan", "machine": "UML guest", "channel": "vcan0",
         "duration_s": 2.0, "axes_count": 3,
         "axes": [_axis(0, True), _axis(1, False, "FEEDBACK_TIMEOUT"), _axis(2, True)],
         "bus_load": wire_load(raw, 3, 1e6, 70.0), "bench_load": None, "mcap": "run.mcap",
         "errors": [], "ok": False, "settled": False}
    text = bench.format_axes_report(r)
    rows = [ln.split() for ln in text.splitlines() if ln.split()[:1] in (["0"], ["1"], ["2"])]
    assert [row[0] for row in rows] == ["0", "1", "2"]
    assert rows[1][1] == "NO" and "FEEDBACK_TIMEOUT" in rows[1]
    assert "ERROR (node 1): plant1 died during the run" in text
    assert text.splitlines()[-1].strip() == "result            FAILED: node 1".strip()
    assert "WARNING: bus load 72.0 %" in text
    assert "at most 4 such axes, 2 below 70 %" in text  # the 72 % peak: 24 % per axis
