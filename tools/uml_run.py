#!/usr/bin/env python3
"""``python3 tools/uml_run.py -- CMD``: run CMD in a user-mode-Linux guest with vcan0 up.

Why a separate file: CI and users call the runner by this path from a fresh clone, before anything
is installed. The runner itself is ``tools/testbed/uml.py`` (importable as
``otsm_tools.testbed.uml``); this script only executes it, standard library only.
"""

import runpy
from pathlib import Path

if __name__ == "__main__":
    runpy.run_path(str(Path(__file__).resolve().parent / "testbed" / "uml.py"), run_name="__main__")
