"""`python -m otsm_tools.sim`."""

import sys

from otsm_tools.sim.cli import main

sys.exit(main())
