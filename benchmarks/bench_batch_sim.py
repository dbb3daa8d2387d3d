#!/usr/bin/env python3
"""Throughput of the vectorised batch simulator vs the per-step Python loop.

Prints trajectory-steps per second for

* ``simulate_batch`` over N trajectories (default N = 10,000, 3,000 steps of 1 ms), and
* ``simulate`` -- the per-step Python loop the daemon's objects run in -- timed on a subset of
  the same trajectories (default 20) and extrapolated linearly to N (each trajectory is an
  independent run of the same length, so the loop's cost is linear in N),

and their ratio -- once with the regime tracker and once with ``regime=False`` (settling
figures only).  In each pair both paths do the same work (law, [regime tracker,]
perturbation, encoder, plant, metrics), and the subset's metrics are checked against the
batch rows.  Each figure is the best of ``--repeat`` interleaved runs (the host is shared and
noisy).  Figures only, no thresholds.

    .venv/bin/python benchmarks/bench_batch_sim.py [--n 10000] [--steps 3000] [--scenario none]
                                              [--sweep x0|alpha] [--subset 20] [--repeat 3]
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from otsm_rt.config import load_scenario  # noqa: E402
from otsm_tools.sim.engine import (  # noqa: E402
    batch_metrics,
    metrics,
    simulate,
    simulate_batch,
    with_alpha,
)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=10_000, help="trajectories (default 10000)")
    ap.add_argument("--steps", type=int, default=3_000, help="steps per trajectory")
    ap.add_argument("--scenario", default="none", help="scenario name or path (default none)")
    ap.add_argument("--sweep", choices=("x0", "alpha"), default="x0",
                    help="what varies across trajectories: x0 in [-2, 2] or alpha in [0.1, 1]")
    ap.add_argument("--subset", type=int, default=20,
                    help="trajectories timed with the per-step loop (extrapolated to N)")
    ap.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    args = ap.parse_args(argv)

    sc = load_scenario(args.scenario)
    dt = sc.plant.period_s
    duration = args.steps * dt
    n = args.n
    if args.sweep == "x0":
        values = np.linspace(-2.0, 2.0, n)
        kw = {"x0": values}
    else:
        values = np.linspace(0.1, 1.0, n)
        kw = {"alphas": values}

    idx = np.unique(np.linspace(0, n - 1, min(args.subset, n)).round().astype(int))
    scenarios = [
        _with_x0(sc, float(values[i])) if args.sweep == "x0" else with_alpha(sc, float(values[i]))
        for i in idx
    ]
    print(f"machine: {platform.node()} ({platform.machine()}, {os.cpu_count()} CPUs), "
          f"python {platform.python_version()}, numpy {np.__version__}")
    print(f"scenario {sc.name!r}, sweep over {args.sweep}, dt = {dt * 1e3:g} ms, "
          f"{args.steps + 1} samples per trajectory, N = {n}, best of {args.repeat}")
    for regime in (True, False):
        _compare(sc, kw, scenarios, idx, n, duration, args.repeat, regime)
    return 0


def _compare(sc, kw, scenarios, idx, n, duration, repeat, regime) -> None:
    t_batch = t_loop = float("inf")
    batch = None
    results: list = []
    for _ in range(repeat):  # interleaved, so both see the same (noisy) host
        gc.collect()
        t0 = time.perf_counter()
        batch = simulate_batch(sc, duration_s=duration, record=False, regime=regime, **kw)
        t_batch = min(t_batch, time.perf_counter() - t0)
        gc.collect()
        t0 = time.perf_counter()
        results = [simulate(sci, duration_s=duration, regime=regime) for sci in scenarios]
        t_loop = min(t_loop, time.perf_counter() - t0)
    assert batch is not None
    bm = batch_metrics(batch)
    agree = 0
    for i, r in zip(idx, results, strict=True):
        m = metrics(r, tol=batch.tol)
        # (numpy's and libm's exp/pow may differ in the last bit: final |x1| to 1e-9)
        agree += all(m[k] == bm[i][k] for k in m if k != "final_abs_x1") and _close(
            m["final_abs_x1"], bm[i]["final_abs_x1"])
    steps = batch.steps + 1  # samples per trajectory, as both paths compute them
    rate_batch = n * steps / t_batch
    rate_loop = len(idx) * steps / t_loop
    t_loop_n = t_loop * n / len(idx)
    what = "with the regime tracker" if regime else "regime=False (no tracker)"
    print(f"\n[{what}]")
    print(f"vectorised  simulate_batch  N = {n:6d}: {t_batch:8.3f} s   "
          f"{rate_batch:12.4g} trajectory-steps/s   ({t_batch / steps * 1e6:.1f} us per step)")
    print(f"python loop simulate        N = {len(idx):6d}: {t_loop:8.3f} s   "
          f"{rate_loop:12.4g} trajectory-steps/s   ({t_loop / len(idx) / steps * 1e6:.2f} us "
          f"per trajectory-step)")
    print(f"  (loop timed on {len(idx)} of the {n} trajectories and extrapolated linearly: "
          f"~{t_loop_n:.1f} s for all {n})")
    print(f"ratio vectorised / loop: {rate_batch / rate_loop:.0f}x")
    print(f"metrics of the {len(idx)} loop runs identical to the batch rows: {agree}/{len(idx)}")


def _close(a, b) -> bool:
    if a is None or b is None:
        return a is b
    return abs(a - b) <= 1e-9 * max(abs(a), abs(b)) + 1e-300


def _with_x0(sc, x0: float):
    import dataclasses

    return dataclasses.replace(sc, plant=dataclasses.replace(sc.plant, initial_position=x0))


if __name__ == "__main__":
    raise SystemExit(main())
