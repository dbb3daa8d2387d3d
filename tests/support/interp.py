"""A fresh interpreter's view of imports (this test process has long imported everything the
other tests use, so its own ``sys.modules`` proves nothing)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def modules_after(code: str) -> set[str]:
    """``sys.modules`` of a new interpreter after running *code*."""
    r = subprocess.run([sys.executable, "-c", f"{code}\nimport sys\nprint(*sorted(sys.modules))"],
                       cwd=REPO, capture_output=True, text=True, timeout=120, check=True)
    return set(r.stdout.split())
