"""Where the shipped configuration lives, for a checkout and for an installed package.

The DBC and the YAML files under ``config/`` are the single source of truth; nothing is copied
into the package, so the two can never drift.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ENV_CONFIG_DIR = "OTSM_CONFIG_DIR"


def config_dir() -> Path:
    """Return the directory holding ``otsm.dbc``, ``controller.yaml``, ``scenarios/``...

    Order: ``$OTSM_CONFIG_DIR``, the checkout's ``config/`` (editable installs and tests),
    then ``<prefix>/share/otsm-rt/config`` (wheel installs).
    """
    env = os.environ.get(ENV_CONFIG_DIR)
    if env:
        return Path(env)
    checkout = Path(__file__).resolve().parent.parent / "config"
    if checkout.is_dir():
        return checkout
    return Path(sys.prefix) / "share" / "otsm-rt" / "config"


def dbc_path() -> Path:
    return config_dir() / "otsm.dbc"


def scenarios_dir() -> Path:
    return config_dir() / "scenarios"
