"""`python -m otsm_tools.tune`."""

import sys

from otsm_tools.tune.cli import main

sys.exit(main())
