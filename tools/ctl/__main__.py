"""`python -m otsm_tools.ctl`."""

import sys

from otsm_tools.ctl.cli import main

sys.exit(main())
