"""`python -m otsm_tools.trace`."""

import sys

from otsm_tools.trace.cli import main

sys.exit(main())
