"""Synthetic switching-function sequences for the regime trackers' tests."""

from __future__ import annotations

import numpy as np


def random_walks(seed, n, length):
    """s sequences mixing reaching, chatter, twisting-like swings, exact zeros and NaN."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        steps = rng.normal(size=length) * rng.choice([1e-4, 1e-2, 1e-1], size=length)
        drift = -np.sign(np.cumsum(steps)) * rng.random() * 0.02
        s = np.cumsum(steps + drift) + rng.normal() * 0.1
        s[rng.random(length) < 0.01] = 0.0
        s[rng.random(length) < 0.005] = np.nan
        out.append(s)
    return np.array(out)
