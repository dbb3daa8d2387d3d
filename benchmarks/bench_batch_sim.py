#!/usr/bin/env python3
"""Throughput of the batch simulator's backends against the per-step Python loop.

For every shipped scenario (or those named), with the regime tracker and without
(``regime=False``), times

* ``simulate_batch`` over N trajectories (default N = 10,000, 3,000 steps of 1 ms) on each
  backend: ``numba`` (the compiled kernel, the ``fast`` extra) and ``numpy`` (its fallback);
* ``simulate`` -- the per-step Python loop the daemon's objects run in -- on a subset of the
  same trajectories (default 20), extrapolated linearly to N (each trajectory is an independent
  run of the same length, so the loop's cost is linear in N).

The runs are interleaved (loop, numba, numpy, in a rotating order) ``--repeat`` times, and each
repeat gives one ratio per backend from its own adjacent runs: the table shows min / median /
max of those, so a burst of load on the shared host moves one repeat, not the figure.  The
ratios are given on wall time and on process CPU time (which leaves out the time the process
waited for a core).  Load is noted as the load average before and after, and as the batch runs'
CPU share (CPU time over wall time: 1.00 when the run had its core to itself).  Every figure is a ratio of times
measured side by side; absolute times depend on the host.  The loop's metrics are checked
against the batch rows of each backend, and the backends' regime histories against each other.
Figures only, no thresholds.

    .venv/bin/python benchmarks/bench_batch_sim.py [SCENARIO ...] [--n 10000] [--steps 3000]
        [--sweep x0|alpha] [--subset 20] [--repeat 7] [--backend numba numpy]
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from otsm_rt.config import list_scenarios, load_scenario  # noqa: E402
from otsm_tools.sim.engine import (  # noqa: E402
    batch_metrics,
    metrics,
    simulate,
    simulate_batch,
    with_alpha,
)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", nargs="*", help="scenario names or paths (default: all shipped)")
    ap.add_argument("--n", type=int, default=10_000, help="trajectories (default 10000)")
    ap.add_argument("--steps", type=int, default=3_000, help="steps per trajectory")
    ap.add_argument("--sweep", choices=("x0", "alpha"), default="x0",
                    help="what varies across trajectories: x0 in [-2, 2] or alpha in [0.1, 1]")
    ap.add_argument("--subset", type=int, default=20,
                    help="trajectories timed with the per-step loop (extrapolated to N)")
    ap.add_argument("--repeat", type=int, default=7, help="interleaved repeats (>= 3)")
    ap.add_argument("--backend", nargs="+", choices=("numba", "numpy"), default=None,
                    help="batch backends to time (default: both, numpy alone without numba)")
    args = ap.parse_args(argv)
    if args.backend is None:
        args.backend = ["numba", "numpy"] if _numba_version() != "not installed" else ["numpy"]
    if args.repeat < 3:
        ap.error("--repeat must be >= 3 (min / median / max)")

    names = args.scenario or list_scenarios()
    print(f"machine: {platform.node()} ({platform.machine()}, {os.cpu_count()} CPUs), "
          f"python {platform.python_version()}, numpy {np.__version__}, "
          f"numba {_numba_version()}")
    print(f"N = {args.n} trajectories x {args.steps} steps (sweep over {args.sweep}), loop on "
          f"{args.subset} of them, {args.repeat} interleaved repeats; "
          f"load average {_load()} at the start")
    print("\n| scenario | tracker | backend | batch s | loop us/step | CPU share | "
          "ratio (wall) min / median / max | ratio (CPU) min / median / max | agree |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in names:
        sc = load_scenario(name)
        case = _Case.of(sc, args)
        for backend in args.backend:  # load or compile the kernel before any timing
            simulate_batch(sc, duration_s=10 * case.dt, x0=[0.5], backend=backend)
        for regime in (True, False):
            _compare(case, args.backend, args.repeat, regime)
    print(f"\nload average {_load()} at the end")
    return 0


@dataclasses.dataclass
class _Case:
    sc: object
    dt: float
    duration: float
    n: int
    kw: dict
    idx: np.ndarray
    scenarios: list

    @classmethod
    def of(cls, sc, args) -> _Case:
        dt = sc.plant.period_s
        n = args.n
        if args.sweep == "x0":
            values = np.linspace(-2.0, 2.0, n)
            kw = {"x0": values}
        else:
            values = np.linspace(0.1, 1.0, n)
            kw = {"alphas": values}
        idx = np.unique(np.linspace(0, n - 1, min(args.subset, n)).round().astype(int))
        scenarios = [
            _with_x0(sc, float(values[i])) if args.sweep == "x0"
            else with_alpha(sc, float(values[i]))
            for i in idx
        ]
        return cls(sc, dt, args.steps * dt, n, kw, idx, scenarios)


def _compare(case: _Case, backends: list[str], repeat: int, regime: bool) -> None:
    runs = ["loop", *backends]
    wall: dict[str, list[float]] = {r: [] for r in runs}
    cpu: dict[str, list[float]] = {r: [] for r in runs}
    out: dict[str, object] = {}
    for rep in range(repeat):
        order = runs[rep % len(runs):] + runs[:rep % len(runs)]  # rotate: no fixed position
        for what in order:
            gc.collect()
            c0, t0 = time.process_time(), time.perf_counter()
            if what == "loop":
                res = [simulate(s, duration_s=case.duration, regime=regime)
                       for s in case.scenarios]
            else:
                res = simulate_batch(case.sc, duration_s=case.duration, record=False,
                                     regime=regime, backend=what, **case.kw)
            wall[what].append(time.perf_counter() - t0)
            cpu[what].append(time.process_time() - c0)
            out[what] = res
    scale = case.n / len(case.idx)  # the loop's time extrapolated to N
    steps = round(case.duration / case.dt) + 1
    loop_us = statistics.median(wall["loop"]) / (len(case.idx) * steps) * 1e6
    tracker = "yes" if regime else "no"
    for b in backends:
        share = sum(cpu[b]) / sum(wall[b])
        agree = _agree(out["loop"], out[b], case.idx)
        if b != backends[0] and regime:
            same = np.array_equal(out[b].regime, out[backends[0]].regime)
            agree += f", regimes {'=' if same else '!='} {backends[0]}"
        print(f"| {case.sc.name} | {tracker} | {b} | {statistics.median(wall[b]):.3f} | "
              f"{loop_us:.2f} | {share:.2f} | {_spread(wall['loop'], wall[b], scale)} | "
              f"{_spread(cpu['loop'], cpu[b], scale)} | {agree} |")


def _spread(loop: list[float], batch: list[float], scale: float) -> str:
    """min / median / max over the repeats of (loop time * scale) / batch time."""
    r = sorted(t * scale / tb for t, tb in zip(loop, batch, strict=True))
    return f"{r[0]:.0f} / {statistics.median(r):.0f} / {r[-1]:.0f}x"


def _agree(loop_results: list, batch, idx: np.ndarray) -> str:
    """How many loop runs have exactly the batch row's metrics (final |x1|: to 1e-12)."""
    bm = batch_metrics(batch)
    ok = 0
    for i, r in zip(idx, loop_results, strict=True):
        m = metrics(r, tol=batch.tol)
        ok += all(m[k] == bm[i][k] for k in m if k != "final_abs_x1") and _close(
            m["final_abs_x1"], bm[i]["final_abs_x1"])
    return f"{ok}/{len(idx)}"


def _close(a, b) -> bool:
    if a is None or b is None:
        return a is b
    return abs(a - b) <= 1e-12


def _with_x0(sc, x0: float):
    return dataclasses.replace(sc, plant=dataclasses.replace(sc.plant, initial_position=x0))


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _numba_version() -> str:
    try:
        import numba
    except ImportError:
        return "not installed"
    return numba.__version__


if __name__ == "__main__":
    raise SystemExit(main())
