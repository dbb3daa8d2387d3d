"""``python -m plant_emulator`` == ``otsm-plant``."""

import sys

from plant_emulator.cli import main

sys.exit(main())
