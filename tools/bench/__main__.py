"""`python -m otsm_tools.bench`."""

import sys

from otsm_tools.bench.cli import main

sys.exit(main())
