"""``otsm-tune`` on the HIL bench (SocketCAN; the UML guest in CI): identify, retune, verify.

A bench run on a plant twice as heavy as the controller's model (friction scenario: m = 0.2,
the controller assumes 0.1; alpha_eff = 0.3 < 1/3, so it twists), ``otsm-tune`` on its MCAP,
then a second bench run of the same plant with the config ``otsm-tune`` wrote.  Both runs use
``--no-rt``: in the one-CPU guest SCHED_FIFO loops starve the recorder (its trace then loses
frames) and the loops' own latency is lower without it (see tests/integration_helpers.py).
No timing thresholds: the settling time is the plant's, read from the trace.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from support.bench import CALM, REPO, RUN_TIMEOUT_S, report_of, run_bench

from otsm_rt.config import load_scenario, to_dict
from otsm_tools.tune import cli as tune_cli

pytestmark = pytest.mark.vcan

PLANT_MASS = 0.2
DURATION = ("--duration", "2.5")
BENCH = ("--bus", "socketcan", "--json", "--no-plot", "--no-rt", *DURATION, *CALM)


#: Recordings tried for the first run. A loaded guest can stall the drive every few ms; otsm-tune
#: then refuses the trace (exit EXIT_NOT_IDENTIFIED, too few clean stretches), rightly, and
#: that says nothing about tuning: the run is recorded again, once.
RECORDINGS = 2


def test_tune_a_heavier_axis_and_run_the_written_config(tmp_path: Path) -> None:
    cfg = tmp_path / "axis0.yaml"
    for attempt in range(1, RECORDINGS + 1):
        first = run_bench("--scenario", "friction", "--set", f"plant.mass={PLANT_MASS}",
                          "--out", str(tmp_path / f"run1-{attempt}"), *BENCH)
        r1 = report_of(first)
        assert r1["settled"], first.stdout + first.stderr
        tune = subprocess.run([sys.executable, "-m", "otsm_tools.tune", r1["mcap"], "--json",
                               "--write-config", str(cfg)], cwd=REPO, capture_output=True,
                              text=True, timeout=RUN_TIMEOUT_S)
        if tune.returncode != tune_cli.EXIT_NOT_IDENTIFIED or attempt == RECORDINGS:
            break
        print(f"recording {attempt} refused by otsm-tune, recorded again: {tune.stderr.strip()}")
    assert tune.returncode == 0, tune.stdout + tune.stderr
    res = json.loads(tune.stdout)
    assert abs(res["mass"] / PLANT_MASS - 1.0) < 0.10, res
    assert res["recorded"]["mass"] == 0.1 and res["regime"] is not None

    # the same plant under the written controller config
    plant = to_dict(load_scenario("friction", [f"plant.mass={PLANT_MASS}"]).plant)
    scenario = tmp_path / "tuned.yaml"
    scenario.write_text(yaml.safe_dump({
        "name": "tuned", "description": "friction, m = 0.2, the config otsm-tune wrote",
        "duration_s": 2.5, "controller": yaml.safe_load(cfg.read_text()), "plant": plant}))
    second = run_bench("--scenario", str(scenario), "--out", str(tmp_path / "run2"), *BENCH)
    r2 = report_of(second)
    assert second.returncode == 0, second.stdout + second.stderr
    assert r2["alpha"] == res["alpha"]
    print(f"m_hat {res['mass']:.4g} alpha {res['alpha']} predicted "
          f"{res['predicted_settling_time_s']:.3f} s ({res['regime']}), measured "
          f"{r2['settling_time_s']:.3f} s ({r2['regime']}); first run "
          f"{r1['settling_time_s']:.3f} s ({r1['regime']}); perturbation {res['perturbation']['model']}")
    assert r2["settling_time_s"] == pytest.approx(res["predicted_settling_time_s"], rel=0.10)
