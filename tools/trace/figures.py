"""The paper's Fig. 1 and the zoomed steady state for a recorded run (``otsm-trace plot``).

The figures themselves are :mod:`otsm_tools.sim.plots`' (one drawing for the simulator and the
trace); this module only feeds them a run: the recorded trajectory over the time-optimal
parabola of the recorded controller's m and U, and x1(t) after it settled.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

SETTLE_TOL = 1e-2  # the settling band of otsm-sim and otsm-bench


def extra_paper_figures(t: np.ndarray, x1: np.ndarray, x2: np.ndarray, cfg: Any,
                        out: Path) -> list[Path]:
    """``time_optimal.png`` (Fig. 1 with the run) and ``steady_state.png`` (the zoom of
    Fig. 4) into ``out``; ``t`` in seconds from the first Encoder frame."""
    from otsm_tools.sim import plots
    from otsm_tools.sim.engine import settling_time

    start = float(x1[0]) if x1.size and x1[0] != 0.0 else -1.0
    p1 = plots.plot_time_optimal(cfg.mass, cfg.force_bound, out / "time_optimal.png",
                                 x1_0=start, trajectory=(x1, x2, "recorded run"))
    settle = settling_time(t, x1, SETTLE_TOL) if t.size else None
    idx = None if settle is None else int(np.searchsorted(t, settle))
    p2 = plots.plot_steady_state(t, x1, out / "steady_state.png", settle_index=idx,
                                 title=f"recorded run, settled (|x1| < {SETTLE_TOL:g}) at "
                                 + ("never" if settle is None else f"{settle:.3f} s"))
    return [p1, p2]
