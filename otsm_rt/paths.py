"""Where the shipped configuration lives, for a checkout and for an installed package.

The DBC and the YAML files under ``config/`` are the single source of truth; nothing is copied
into the package, so the two can never drift.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ENV_CONFIG_DIR = "OTSM_CONFIG_DIR"


def shipped_dir(name: str, env_var: str) -> Path:
    """Return a shipped data directory (``config``, ``systemd``...).

    Order: ``$<env_var>``, the checkout's ``<name>/`` (editable installs and tests), then
    ``<prefix>/share/otsm-rt/<name>`` (wheel installs, see pyproject's data-files).
    """
    env = os.environ.get(env_var)
    if env:
        return Path(env)
    checkout = Path(__file__).resolve().parent.parent / name
    if checkout.is_dir():
        return checkout
    return Path(sys.prefix) / "share" / "otsm-rt" / name


def config_dir() -> Path:
    """The directory holding ``otsm.dbc``, ``controller.yaml``, ``scenarios/``..."""
    return shipped_dir("config", ENV_CONFIG_DIR)


def dbc_path() -> Path:
    return config_dir() / "otsm.dbc"


def scenarios_dir() -> Path:
    return config_dir() / "scenarios"
